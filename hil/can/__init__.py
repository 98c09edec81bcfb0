"""CAN bus access that every protocol family on the bus shares.

What is here knows buses, not frames' meaning: python-can's bus configuration and
opening (:mod:`.busconfig`), a frame's receive time (:mod:`.timestamps`), the loopback
hub that joins two processes without kernel CAN (:mod:`.hub`), a node's CAN log
(:mod:`.canlog`) and the worst-case time a frame occupies the bus (:mod:`.frame_timing`). Each protocol family is a subpackage: the
project's own DBC protocol is :mod:`hil.can.native`; the rig's CANopen device profiles
(CiA 408, 406, 404) get a subpackage beside it.

Imports allowed: controller.errors, hil.errors
Imports forbidden: cantools, canopen, rerun
"""
