"""The Ray edge: perception in actor pools, tracking and consensus per scene as tasks, bulk jobs.

Everything here calls the pure, Ray-free stages of :mod:`trackref3d`; only this package (and
``jobs/``) imports Ray. Entry points: :func:`run_label_job` (many scenes, one job) and
:func:`run_train_job` (one field per published scene).
"""

from trackref3d.pipeline.label_job import LabelJobConfig, run_label_job
from trackref3d.pipeline.scenes import resolve_scenes
from trackref3d.pipeline.summary import JobSummary, SceneReport

__all__ = ["JobSummary", "LabelJobConfig", "SceneReport", "resolve_scenes", "run_label_job"]
