"""Rig files shipped with the toolkit (``emulated.toml``: the emulator's rig, the reference)
and the EDS files of the emulated devices (``eds/``, written by ``tools/write_eds.py``).

Data only: load a rig file with :func:`hil.can.canopen.rig.load_rig`.

Imports allowed: (none)
Imports forbidden: (everything)
"""
