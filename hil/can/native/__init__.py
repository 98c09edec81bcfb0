"""The project's own CAN protocol between the controller node and the plant emulator.

One DBC file (``arcbf.dbc``) defines every frame; :mod:`.protocol` loads it with cantools
and encodes frames with their AUTOSAR E2E profile 2 CRC and alive counter,
:mod:`.receiver` checks and decodes what arrives (and counts what it rejects),
:mod:`.heartbeat` sends a node's heartbeat (from the kernel on socketcan),
:mod:`.busload` computes the frame set's worst-case bus load, and the controller's two
links implement the loops' :class:`~hil.loops.link.PlantLink` seam over it:
:mod:`.lockstep_link` and :mod:`.realtime_link` (what they share: :mod:`.links`). The
plant emulator's node speaks the same protocol from the other side.

It knows frames and the seam's data types, no control law, loop, telemetry or rig file.

Imports allowed: controller.types, controller.errors, hil.errors, hil.can.busconfig,
    hil.can.frame_timing, hil.can.queued_log, hil.can.timestamps, hil.loops.link
Imports forbidden: canopen, rerun
"""
