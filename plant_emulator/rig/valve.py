"""The CiA 408 device state machine of the emulated valve: pure logic, no bus, no clock.

States (status word 0x6041 bits 0-3, R M H D) and the control word 0x6040 that moves
between them (:mod:`hil.can.canopen.profiles`)::

    NOT_READY --(power on)--> INIT --> DISABLED <--> HOLD <--> ACTIVE
                                           ^                      |
      (R rising edge in a fault state) ----+   fault: FAULT_REACTION -> FAULT_HOLD

* The control word's D, H and M bits demand DISABLED, HOLD or ACTIVE; D clear demands
  NOT_READY. Moving above DISABLED needs the hardware enable input (:attr:`enable_input`).
* ACTIVE drives the spool to the bus setpoint (0x6300 sub 1), HOLD and FAULT_HOLD to the
  hold setpoint (0x6314), every other state to neutral (the spool centred, u = 0).
* :meth:`trip` (the RPDO watchdog, a lost enable) enters FAULT_REACTION, which the node
  announces with an EMCY; the next :meth:`settle` moves on to FAULT_HOLD. In a fault
  state the control word is ignored until bit 3 (R) rises: the fault is cleared and the
  valve goes to DISABLED, from where the master walks it up again.
"""

from __future__ import annotations

from hil.can.canopen.profiles import (
    CW_RESET,
    FAULT_STATES,
    FULL_STROKE_COUNTS,
    STATE_BITS,
    demanded_state,
)


class Cia408Valve:
    """The valve's device state machine (see the module docstring).

    Args:
        u_max_v: the model's valve input at 100 % stroke (16384 counts) [V].
    """

    def __init__(self, u_max_v: float) -> None:
        self.u_max_v = float(u_max_v)
        self.state = "NOT_READY"
        self.enable_input = True
        """The hardware enable input (a real valve's pin); False keeps it at DISABLED."""
        self.control_word = 0
        self.setpoint_counts = 0
        self.hold_counts = 0
        self.fault_code = 0
        """The EMCY code of the latched fault, 0 when there is none."""
        self.fault_resets = 0
        self.setpoint_clips = 0

    def power_on(self) -> None:
        """Boot: NOT_READY -> INIT -> DISABLED (whatever the state was; faults cleared)."""
        self.state = "DISABLED"
        self.control_word = 0
        self.setpoint_counts = 0
        self.fault_code = 0

    @property
    def status_word(self) -> int:
        return STATE_BITS[self.state]

    @property
    def in_fault(self) -> bool:
        return self.state in FAULT_STATES

    def command(self, control_word: int) -> None:
        """A control word from the bus (RPDO or SDO)."""
        previous, self.control_word = self.control_word, int(control_word) & 0xFFFF
        if self.in_fault:
            if self.control_word & CW_RESET and not previous & CW_RESET:
                self.fault_resets += 1
                self.fault_code = 0
                self.state = "DISABLED"
            return
        if self.state in ("NOT_READY", "INIT"):
            return
        demanded = demanded_state(self.control_word)
        if demanded in ("HOLD", "ACTIVE") and not self.enable_input:
            demanded = "DISABLED"
        self.state = "DISABLED" if demanded == "NOT_READY" else demanded

    def set_setpoint(self, counts: int) -> None:
        """The spool setpoint 0x6300 sub 1 (held to +-16384, 100 % stroke; clips counted)."""
        counts = int(counts)
        if counts > FULL_STROKE_COUNTS or counts < -FULL_STROKE_COUNTS:
            self.setpoint_clips += 1
            counts = FULL_STROKE_COUNTS if counts > 0 else -FULL_STROKE_COUNTS
        self.setpoint_counts = counts

    def trip(self, emcy_code: int) -> bool:
        """Enter FAULT_REACTION with ``emcy_code`` latched; False if already in a fault state."""
        if self.in_fault:
            return False
        self.state = "FAULT_REACTION"
        self.fault_code = int(emcy_code)
        return True

    def settle(self) -> None:
        """The fault reaction is over: FAULT_REACTION -> FAULT_HOLD."""
        if self.state == "FAULT_REACTION":
            self.state = "FAULT_HOLD"

    def set_enable_input(self, enabled: bool) -> None:
        """The hardware enable; dropping it in HOLD or ACTIVE falls back to DISABLED."""
        self.enable_input = bool(enabled)
        if not enabled and self.state in ("HOLD", "ACTIVE"):
            self.state = "DISABLED"

    @property
    def u_v(self) -> float:
        """The model's valve input now [V]: the setpoint in ACTIVE, the hold setpoint in
        HOLD and FAULT_HOLD, neutral (0) otherwise."""
        if self.state == "ACTIVE":
            counts = self.setpoint_counts
        elif self.state in ("HOLD", "FAULT_HOLD"):
            counts = self.hold_counts
        else:
            return 0.0
        return counts * self.u_max_v / FULL_STROKE_COUNTS
