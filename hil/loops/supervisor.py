"""Supervision of the controller node: a small explicit state machine.

States (the ``node_state`` of ControllerHeartbeat, DBC labels)::

    INACTIVE --activate()--> ACTIVE --stop()--> INACTIVE
        |                      |
        +------fault()---------+----> FAULT  (latched; left only by reset())

* Valve commands go out only in ACTIVE (:attr:`Supervisor.commands_allowed`).
* Entering FAULT is reported once, with a reason and an operator message; the loop then
  sends the safe command (0 V, enable off, mode safe_stop) first and keeps sending it
  every period (:attr:`Supervisor.safe_command_required`).
* FAULT is latched: further faults are counted but keep the first reason, and only
  :meth:`Supervisor.reset` (the operator, or a restart of the node) leaves it.

The supervisor owns no clock: every transition takes the loop's time ``t_s``.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import asdict, dataclass

from controller.errors import ArcHilError


class State(enum.StrEnum):
    """Supervisor state; the values are the DBC's ControllerHeartbeat node_state labels."""

    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"


class FaultReason(enum.StrEnum):
    """Why the supervisor entered FAULT."""

    SENSOR_TIMEOUT = "sensor_timeout"
    """A sensor frame is older than its timeout (or a lockstep answer did not come)."""
    VALVE_FAULT = "valve_fault"
    """ValveStatus reports state fault."""
    MEASUREMENT_ERROR = "measurement_error"
    """The controller raised MeasurementError (non-finite or unphysical measurement)."""
    TRANSPORT_ERROR = "transport_error"
    """The bus failed, or the lockstep protocol lost step with the emulator."""
    DEVICE_FAULT = "device_fault"
    """A rig device sent an EMCY, its heartbeat stopped, or it left OPERATIONAL (CANopen)."""
    ANGLE_STEP = "angle_step"
    """q moved more in one period than the valve can move the arm (:mod:`.plausibility`)."""
    RATE_RANGE = "rate_range"
    """|dq| beyond what the valve can drive."""
    PRESSURE_RANGE = "pressure_range"
    """P1, P2 or Ps outside what the supply allows."""
    SUPPLY_COLLAPSE = "supply_collapse"
    """Ps fell below 70 % of the scenario's supply pressure."""
    FROZEN_CHANNEL = "frozen_channel"
    """A noisy channel repeated one value longer than its noise makes likely."""
    TRACKING_LIMIT = "tracking_limit"
    """|q - q_d| beyond the limit: the arm does not follow."""
    TRAJECTORY = "trajectory"
    """The motion cannot be followed from where the arm was at activation (TrajectoryError)."""
    CONTROLLER_GUARD = "controller_guard"
    """The controller guard found the law gone wrong (``--fallback fault``: :mod:`.guard`)."""
    MODEL_RESIDUAL = "model_residual"
    """The force balance of eq. (5) does not close: P1/P2 swapped, a leak, a wrong area (:mod:`.residuals`)."""
    FLOW_RESIDUAL = "flow_residual"
    """The angle's stroke disagrees with the valve's flow: a wrong scale, a reversed encoder, a lag."""


class SupervisorError(ArcHilError):
    """A transition the state machine does not allow (e.g. activate while in FAULT)."""


@dataclass(frozen=True, slots=True)
class SupervisorEvent:
    """One transition, as written to metrics.json."""

    t_s: float
    from_state: State
    to_state: State
    reason: str
    message: str

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["from_state"], d["to_state"] = str(self.from_state), str(self.to_state)
        return d


class Supervisor:
    """INACTIVE -> ACTIVE -> FAULT, with an operator message; see the module docstring.

    Args:
        on_event: called with every :class:`SupervisorEvent` (e.g. print the operator
            message). It runs inside the control loop: keep it short.
    """

    def __init__(self, on_event: Callable[[SupervisorEvent], None] | None = None) -> None:
        self._state = State.INACTIVE
        self._on_event = on_event
        self.events: list[SupervisorEvent] = []
        self.fault_reason: FaultReason | None = None
        self.fault_t_s: float | None = None
        self.operator_message = "inactive: waiting to start"
        self.further_faults = 0
        """Faults reported while already in FAULT (kept out of the event list)."""

    @property
    def state(self) -> State:
        return self._state

    @property
    def commands_allowed(self) -> bool:
        """True only in ACTIVE: the loop may send the controller's valve command."""
        return self._state is State.ACTIVE

    @property
    def safe_command_required(self) -> bool:
        """True in FAULT: the loop must send the safe command every period."""
        return self._state is State.FAULT

    def activate(self, t_s: float, message: str = "active: controller in the loop") -> None:
        """INACTIVE -> ACTIVE (no-op when already ACTIVE).

        Raises:
            SupervisorError: in FAULT; only :meth:`reset` leaves FAULT.
        """
        if self._state is State.ACTIVE:
            return
        if self._state is State.FAULT:
            raise SupervisorError(f"cannot activate in FAULT ({self.fault_reason}); reset first")
        self._transition(t_s, State.ACTIVE, "activate", message)

    def fault(self, t_s: float, reason: FaultReason, detail: str) -> bool:
        """Enter FAULT from any state; return True if this call entered it.

        A fault while already in FAULT is counted in :attr:`further_faults` and keeps the
        first reason (latched).
        """
        if self._state is State.FAULT:
            self.further_faults += 1
            return False
        self.fault_reason = FaultReason(reason)
        self.fault_t_s = t_s
        message = (f"FAULT ({self.fault_reason}): {detail}. Valve commanded to 0 V, enable off; "
                   "restart the controller node (or reset) to resume")
        self._transition(t_s, State.FAULT, str(self.fault_reason), message)
        return True

    def note(self, t_s: float, reason: str, message: str) -> None:
        """An event without a transition (the controller guard's hand-over to the PID): in
        :attr:`events` and to ``on_event`` like a transition, the state unchanged."""
        event = SupervisorEvent(t_s=t_s, from_state=self._state, to_state=self._state, reason=reason,
                                message=message)
        self.events.append(event)
        if self._on_event is not None:
            self._on_event(event)

    def stop(self, t_s: float, message: str = "inactive: run finished") -> None:
        """ACTIVE -> INACTIVE at the end of a run (FAULT stays latched; INACTIVE stays)."""
        if self._state is State.ACTIVE:
            self._transition(t_s, State.INACTIVE, "stop", message)

    def reset(self, t_s: float, operator: str = "operator") -> None:
        """FAULT -> INACTIVE: the operator acknowledged the fault (no-op in other states)."""
        if self._state is State.FAULT:
            self.fault_reason = None
            self.fault_t_s = None
            self._transition(t_s, State.INACTIVE, "reset", f"inactive: fault reset by {operator}")

    def _transition(self, t_s: float, to: State, reason: str, message: str) -> None:
        event = SupervisorEvent(t_s=t_s, from_state=self._state, to_state=to, reason=reason,
                                message=message)
        self._state = to
        self.operator_message = message
        self.events.append(event)
        if self._on_event is not None:
            self._on_event(event)
