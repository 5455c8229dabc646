"""The K x width pre-study: the grid's runs (`grid`), running them resumably (`runner`), their analysis
(`analysis`), plots (`plots`) and the results a finished study writes (`report`)."""

from symmgrid_mjx.study.grid import REGIMES, StudyConfig
from symmgrid_mjx.study.runner import load_study, run_study, train_config

__all__ = ["REGIMES", "StudyConfig", "load_study", "run_study", "train_config"]
