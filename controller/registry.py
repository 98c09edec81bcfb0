"""Controllers by name: the paper's ARCBF, its ablations ARCF and ARCB, and the PID baseline.

:func:`make_controller` also composes: when the scenario's ``[estimation]`` table names a
method, the law is wrapped in :class:`controller.estimation.EstimatingController`, so every
loop, the study and the CAN node get the estimator without a change of theirs.
"""

from __future__ import annotations

from typing import Callable, Protocol

from controller.arc import AdaptiveRobustController
from controller.errors import ConfigError
from controller.estimation import wrap as wrap_with_estimator
from controller.params import Scenario
from controller.pid import PidController
from controller.pressure_observer import ChamberModel
from controller.trajectory import Reference
from controller.types import Measurement, ValveCommand
from controller.valve_aware import ValveAwareArc


class Controller(Protocol):
    """The step contract every controller honours: pure of I/O, state explicit."""

    name: str

    def step(self, t: float, measurement: Measurement) -> ValveCommand: ...

    def reset(self) -> None: ...

    @property
    def signals(self) -> object: ...


def _arc(name: str, scenario: Scenario, trajectory: Reference, *, eps_known: bool,
         friction: bool) -> AdaptiveRobustController:
    """The paper's law, or the valve-aware one where ``[arc.valve]`` models the spool."""
    valve = scenario.valve
    eps = valve.eps_m if eps_known else 0.0
    kwargs = dict(
        arm=scenario.arm, cylinder=scenario.cylinder, supply=scenario.supply,
        friction=scenario.friction, valve=valve, gains=scenario.arc, trajectory=trajectory,
        controller_eps_m=eps, controller_valve_mode=valve.mode,
        friction_compensation=friction, name=name, start_blend_s=scenario.start.blend_s)
    valve_model = scenario.arc.valve
    if not valve_model.dynamic:
        return AdaptiveRobustController(**kwargs)
    signed_eps = eps if valve.mode == "backlash" else -eps
    return ValveAwareArc(valve_model=valve_model, period_s=scenario.timing.control_period_s,
                         chamber_model=ChamberModel(scenario, scenario.arc.nominal_flow_gain_m2_per_s_sqrt_pa,
                                                    signed_eps),
                         **kwargs)


#: name -> factory(scenario, trajectory). ARCBF knows the valve's eps; ARCF assumes eps = 0;
#: ARCB has no friction observer (Section 4). With ``[arc.valve] model = "second_order"`` each
#: of the three is the valve-aware law (:mod:`controller.valve_aware`).
CONTROLLERS: dict[str, Callable[[Scenario, Reference], Controller]] = {
    "ARCBF": lambda s, tr: _arc("ARCBF", s, tr, eps_known=True, friction=True),
    "ARCF": lambda s, tr: _arc("ARCF", s, tr, eps_known=False, friction=True),
    "ARCB": lambda s, tr: _arc("ARCB", s, tr, eps_known=True, friction=False),
    "PID": lambda s, tr: PidController(s.pid, s.valve, tr, start_blend_s=s.start.blend_s),
}


def make_controller(name: str, scenario: Scenario, trajectory: Reference) -> Controller:
    """Build controller ``name`` for ``scenario`` (whose valve is the truth valve of the run).

    With ``scenario.estimation.method`` other than "none" the law comes wrapped in the
    estimator (an :class:`~controller.estimation.EstimatingController`, whose ``name`` and
    ``signals`` are the law's); with "none" (the paper) it is the law itself.

    Raises:
        ConfigError: no controller of that name, or estimation settings that do not go together.
    """
    try:
        factory = CONTROLLERS[name]
    except KeyError:
        raise ConfigError(f"unknown controller {name!r}; choose one of {sorted(CONTROLLERS)}") from None
    return wrap_with_estimator(factory(scenario, trajectory), scenario)
