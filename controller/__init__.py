"""ARCBF design model and control laws (pure computation: no bus, no clock, no files).

Paper: Li, Lin, Jiang, Yu, Yao, "Valve Deadzone/Backlash Compensation for Lifting
Motion Control of Hydraulic Manipulators", Machines 2021, 9(3), 57.

The one file it reads is a scenario's TOML (:mod:`.params`); time comes in as an argument.
Everything else of the project builds on it, and it on nothing of theirs.

numpy and scipy are allowed for one thing: computing fixed gains once, at construction
(:mod:`.estimation`'s Riccati solution and fits, imported inside those functions). The
per-step code is plain floats and ``math``: the laws' arithmetic is compiled by numba
(:mod:`.kernels`, whose parameters and state are numpy arrays allocated at construction),
the rest is plain Python; tests/controller/test_estimation.py checks that no other module
imports numpy or scipy and that no step returns numpy values.

Imports allowed: (none)
Imports forbidden: hil, plant_emulator, tools, can, cantools, canopen, rerun,
    socket, subprocess, threading, time
"""
