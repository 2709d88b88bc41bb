"""The API's request and response bodies (pydantic): what ``/openapi.json`` publishes."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

#: What every URI field must look like (the finer rules, e.g. no '..' segments, are checked by services.auth).
URI_PATTERN = r"^(/|file:///|s3://)[^\x00-\x1f\x7f]+$"
Uri = Annotated[
    str,
    Field(min_length=2, max_length=2048, pattern=URI_PATTERN,
          description="An absolute path, file:///path or s3://bucket/key (no '..' or '.' segments)."),
]  # fmt: skip
Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$", description="A dataset or scene name.")]
Spec = Annotated[str, Field(min_length=1, max_length=2048, description="A backend spec NAME[:PATH][?KEY=VALUE&...].")]
JobState = Literal["queued", "submitted", "running", "succeeded", "failed", "cancelled"]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class JobsQuery(Strict):
    """``GET /v1/jobs``'s query (unknown parameters are refused, so a typo does not list everything)."""

    state: JobState | None = Field(None, description="Only jobs in this state.")
    limit: int = Field(50, ge=1, le=500)
    offset: int = Field(0, ge=0)


class LogsQuery(Strict):
    tail: int = Field(1000, ge=1, le=100000, description="Lines from the end of the log.")


class OverlayQuery(Strict):
    track: int | None = Field(None, description="Highlight this track.")
    labels: bool = Field(True, description="Draw the canonical labels.")


class LabelOptions(Strict):
    """Options of a label job (``trackref3d label-bulk``)."""

    out: Uri = Field(description="Dataset root: scenes publish at <out>/<dataset>/<scene id>.")
    dataset: Name = "default"
    detector: Spec = Field(description="e.g. florence2:/models/Florence-2-large; 'simulated' for SynthRef scenes.")
    segmenter: Spec | None = None
    captioner: Spec | None = None
    tracker: Literal["gaussian", "flow", "none", "oracle"] = "gaussian"
    text_encoder: Spec = "minilm"
    batch_size: int = Field(4, ge=1, le=256)
    workers: int = Field(1, ge=1, le=256)
    pipeline_depth: int = Field(1, ge=1, le=8)
    cpus_per_worker: float = Field(1.0, ge=0, le=256)
    gpus_per_worker: float = Field(0.0, ge=0, le=16)
    max_failed_views: str = Field("10%", pattern=r"^[0-9]{1,6}%?$")
    retries: int = Field(2, ge=0, le=10)
    overwrite: bool = False
    cache: bool = True
    device: Literal["cpu", "cuda"] | None = None


class TrainOptions(Strict):
    """Options of a train job (``trackref3d train-bulk``)."""

    scenes: list[Name] | None = Field(None, max_length=10000, description="Scene ids (default: all published).")
    objective: Literal["hts", "descriptions-only"] = "hts"
    epochs: int | None = Field(None, ge=1, le=1000)
    seed: int = Field(0, ge=0, le=2**31 - 1)
    cpus_per_task: float = Field(1.0, ge=0, le=256)
    gpus_per_task: float = Field(0.0, ge=0, le=16)
    device: Literal["cpu", "cuda"] | None = None
    overwrite: bool = False


class LabelJobRequest(Strict):
    kind: Literal["label"]
    inputs: list[Uri] = Field(min_length=1, max_length=10000, description="Scenes, scene-list files or prefixes of scenes.")
    config: LabelOptions
    idempotency_key: str | None = Field(None, min_length=1, max_length=200)


class TrainJobRequest(Strict):
    kind: Literal["train"]
    inputs: list[Uri] = Field(min_length=1, max_length=100, description="Datasets (<root>/<dataset>).")
    config: TrainOptions = TrainOptions()
    idempotency_key: str | None = Field(None, min_length=1, max_length=200)


JobRequest = Annotated[LabelJobRequest | TrainJobRequest, Field(discriminator="kind")]


class SceneProgress(BaseModel):
    uri: str
    scene_id: str | None = None
    status: str
    views: int = 0
    done: int = 0
    error: str | None = None


class Progress(BaseModel):
    views_done: int = 0
    views_total: int = 0
    scenes_done: int = 0
    scenes_total: int = 0
    scenes: list[SceneProgress] = []


class DatasetRef(BaseModel):
    name: str
    uri: str


class Outputs(BaseModel):
    dataset: DatasetRef | None = None
    summary_uri: str | None = None
    fields_uri: str | None = None


class Job(BaseModel):
    id: str
    kind: Literal["label", "train"]
    state: JobState
    created_at: str
    updated_at: str
    started_at: str | None = None
    finished_at: str | None = None
    idempotency_key: str | None = None
    inputs: list[str]
    config: dict
    outputs: Outputs
    progress: Progress
    error: str | None = None


class JobList(BaseModel):
    jobs: list[Job]
    total: int


class ErrorDetail(BaseModel):
    code: str
    message: str


class ErrorBody(BaseModel):
    error: ErrorDetail


class GrantOut(BaseModel):
    prefix: str
    write: bool


class WhoAmI(BaseModel):
    token_id: str
    name: str
    prefixes: list[GrantOut]


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    version: str
    ray: dict
    jobs: dict[str, int]


class FieldRef(BaseModel):
    id: str
    scene_id: str


class DatasetInfo(BaseModel):
    name: str
    uri: str
    scenes: list[str]
    fields: list[FieldRef]


class DatasetList(BaseModel):
    datasets: list[DatasetInfo]


class RegisterDataset(Strict):
    name: Name
    uri: Uri


class ViewInfo(BaseModel):
    view_id: str
    width: int
    height: int
    masks: int
    image_url: str
    overlay_url: str


class TrackInfo(BaseModel):
    track_id: int
    color: str
    canonical_label: str
    agreement: float
    label_histogram: dict[str, int]
    keyframe_view: str | None
    n_views: int
    descriptions: list[str]
    thumbnail_url: str | None


class FieldLink(BaseModel):
    id: str
    query_url: str


class SceneDetail(BaseModel):
    dataset: str
    scene_id: str
    uri: str
    counts: dict
    backends: dict
    views: list[ViewInfo]
    tracks: list[TrackInfo]
    field: FieldLink | None


class FieldInfo(BaseModel):
    id: str
    dataset: str
    scene_id: str
    uri: str


class FieldList(BaseModel):
    fields: list[FieldInfo]


class QueryRequest(Strict):
    text: str = Field(min_length=1, max_length=1000, pattern=r"\S")
    view: str = Field(min_length=1, max_length=200)
    threshold: float = Field(0.5, gt=0, lt=1)


class QueryStats(BaseModel):
    max: float
    mean: float
    pixels: int
    fraction: float


class QueryResult(BaseModel):
    field: str
    text: str
    view: str
    threshold: float
    width: int
    height: int
    stats: QueryStats
    mask_png: str = Field(description="The binary mask (probability >= threshold) as a base64 PNG.")
    overlay_png: str = Field(description="The mask over the view's image as a base64 PNG.")
