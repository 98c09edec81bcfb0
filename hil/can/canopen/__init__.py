"""The rig's CAN protocol: CANopen with the CiA 408 (valve), 406 (encoder) and 404
(pressure transducer) device profiles, through python-canopen.

* :mod:`.profiles`: what the profiles say (CiA 408 states and control word, which object
  carries which channel, EMCY and SDO abort codes and their meaning);
* :mod:`.rig`: the rig file (TOML: bus, master, defaults, nodes with their EDS, identity,
  PDO mappings, startup SDOs, heartbeat and scaling), checked against each EDS on load;
* :mod:`.codec`: a PDO's frame encoded and decoded in one ``struct`` step from the node's
  object dictionary (types from the EDS);
* :mod:`.network`: python-canopen's ``Network`` with every frame it sends logged and counted;
* :mod:`.master`: the controller as CANopen master: NMT boot, identity and device type
  checks, PDO mapping and startup SDOs written and read back, the valve walked to ACTIVE,
  SYNC, and the stop; :mod:`.check` is ``hil rig check`` on top of it;
* :mod:`.links`: the loops' :class:`~hil.loops.link.PlantLink` seam over CANopen, in
  lockstep (one SYNC, one period) and in real time, with the node supervision
  (heartbeat consumer time, EMCY, NMT state, the valve's status word) that python-canopen
  leaves to the application;
* :mod:`.busload`: the CANopen frame set's worst-case bus load; :mod:`.pdo_cost` what a
  period's PDOs cost through python-canopen's ``PdoMap`` and through the codec.

Imports allowed: controller.types, controller.errors, hil.errors, hil.can.busconfig,
    hil.can.frame_timing, hil.can.queued_log, hil.can.timestamps, hil.can.native.busload,
    hil.loops.link
Imports forbidden: cantools, rerun
"""
