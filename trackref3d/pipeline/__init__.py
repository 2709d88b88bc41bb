"""Running the stages: in one process, or on Ray (perception in actor pools, tracking and
consensus per scene as tasks, bulk jobs).

Everything here calls the pure, Ray-free stages of :mod:`trackref3d`; only this package (and
``jobs/``) imports Ray, and only when a job runs. Entry points: :func:`~trackref3d.pipeline.local.label_scene`
(one scene, in this process, no Ray), :func:`run_label_job` (many scenes, one job) and
:func:`~trackref3d.pipeline.train_job.run_train_job` (one field per published scene).
"""

from trackref3d.pipeline.label_job import LabelJobConfig, run_label_job
from trackref3d.pipeline.scenes import resolve_scenes
from trackref3d.pipeline.summary import JobSummary, SceneReport

__all__ = ["JobSummary", "LabelJobConfig", "SceneReport", "resolve_scenes", "run_label_job"]
