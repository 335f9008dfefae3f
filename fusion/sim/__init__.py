"""Simulated surveys: the tank scenario played through the real recorder (``survey``).

:func:`~fusion.sim.survey.run_survey` drives the simulated robots, winch and rotation unit,
fires the simulated pulser-receiver at each planned station and records everything through
the crash-safe recorder, with the simulator's truth beside the recording. The survey
configurations it reads ship in ``fusion/configs/demo/``. The maps (``fusion.leak``,
``fusion.debris``) never import this package: they see only recordings.
"""

from .survey import SurveyConfig, SurveyResult, load_survey, run_survey

__all__ = ["SurveyConfig", "SurveyResult", "load_survey", "run_survey"]
