"""Simulated surveys: scenarios (``scenario``) played through the real recorder (``survey``).

:func:`~fusion.sim.scenario.load_survey` reads and checks a scenario TOML (tank, outlets,
debris, rig, acquisition, errors, and the stations or the plan).

:func:`~fusion.sim.survey.run_survey` drives the simulated robots, winch and rotation unit,
fires the simulated pulser-receiver at each planned station and records everything through
the crash-safe recorder, with the simulator's truth beside the recording. The survey
configurations it reads ship in ``fusion/configs/demo/``. The maps (``fusion.leak``,
``fusion.debris``) never import this package: they see only recordings.
"""

from .scenario import OutletSpec, PlanSpec, SurveyConfig, load_survey
from .survey import SurveyResult, flow_field, planned_stations, run_survey

__all__ = ["SurveyConfig", "OutletSpec", "PlanSpec", "SurveyResult", "load_survey", "run_survey", "flow_field",
           "planned_stations"]
