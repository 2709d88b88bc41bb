"""The API's request and response bodies (pydantic): what ``/openapi.json`` publishes."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from trackref3d.field.resolve import How
from trackref3d.options import option_fields
from trackref3d.pipeline.options import LabelJobConfig, TrainJobConfig

#: What every URI field must look like (the finer rules, e.g. no '..' segments, are checked by services.auth).
URI_PATTERN = r"^(/|file:///|s3://)[^\x00-\x1f\x7f]+$"
Uri = Annotated[
    str,
    Field(
        min_length=2,
        max_length=2048,
        pattern=URI_PATTERN,
        description="An absolute path, file:///path or s3://bucket/key (no '..' or '.' segments).",
    ),
]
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


def options_model(name: str, record: type, doc: str) -> type[Strict]:
    """The request model of a job's options: one field per option of ``record`` (a job's options
    record, :mod:`trackref3d.pipeline.options`; an embedded record's options too, by their names), with
    its default, bounds, choices and help. An option whose bound 0 lifts takes 0 (or null) for that."""
    kinds = {"uri": Uri, "spec": Spec, "name": Name}
    # Any: create_model takes the fields as keyword arguments beside its own (__base__, __doc__, ...).
    fields: dict[str, Any] = {}
    for f in option_fields(record):
        info = f.info
        limits: dict = {"description": info.help}
        annotation: Any = kinds.get(info.kind, f.base)
        if f.base in (int, float):
            bounds: dict[str, Any] = {"ge": info.minimum, "le": info.maximum, "gt": info.greater_than, "lt": info.less_than}
            annotation = Annotated[f.base, Field(**bounds)]
            if info.unbounded is not None:
                annotation = annotation | Literal[0]
                limits["description"] += f" 0 or null: {info.unbounded}."
        allowed = info.allowed()
        if allowed is not None:
            annotation = Literal[allowed]
        elif info.pattern is not None:
            annotation = Annotated[str, Field(pattern=f"^(?:{info.pattern})$")]
        if info.many:
            annotation = Annotated[list[annotation], Field(max_length=10000)]
        if f.optional:
            annotation = annotation | None
        default = ... if f.required else (list(f.default) if info.many and f.default is not None else f.default)
        fields[f.name] = (annotation, Field(default, **limits))
    return create_model(name, __base__=Strict, __doc__=doc, **fields)


if TYPE_CHECKING:
    # The models' fields are made at runtime from the records, where mypy cannot see them: to mypy
    # each is a Strict model whose fields are Any.
    class _RuntimeFields(Strict):
        def __getattr__(self, name: str) -> Any: ...

    class LabelOptions(_RuntimeFields): ...

    class TrainOptions(_RuntimeFields): ...

else:
    LabelOptions = options_model("LabelOptions", LabelJobConfig, "Options of a label job (``trackref3d label-bulk``).")
    TrainOptions = options_model("TrainOptions", TrainJobConfig, "Options of a train job (``trackref3d train-bulk``).")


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
    state: Literal["running", "finished", "lost"] | None = Field(
        None, description="The job's own summary: running, finished, or lost (a running snapshot whose driver is gone)."
    )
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
    export_uri: str | None = Field(None, description="An export job's output: the COCO file or the Ref-LERF folder.")


class Job(BaseModel):
    id: str
    kind: Literal["label", "train", "export"]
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


class FieldTraining(BaseModel):
    """A run training a field, from the progress it stages beside the field."""

    scene_id: str
    phase: Literal["prepare", "train"] = Field(description="prepare: computing contributions; train: optimiser steps.")
    step: int = Field(description="Optimiser steps done.")
    total_steps: int = Field(description="Steps the run trains in all.")
    epoch: float = Field(description="Passes over the (view, text) pairs done.")


class DatasetInfo(BaseModel):
    name: str
    uri: str
    scenes: list[str]
    fields: list[FieldRef] = Field(description="Published fields (queryable).")
    training: list[FieldTraining] = Field(description="Fields a live run is training (published or not yet).")


class DatasetList(BaseModel):
    datasets: list[DatasetInfo]


class RegisterDataset(Strict):
    name: Name
    uri: Uri


class ExportRequest(Strict):
    """An export of a published scene (``trackref3d dataset export``), written by a job to ``out``."""

    format: Literal["coco", "ref-lerf"] = Field(
        description="coco: one COCO instances JSON file; ref-lerf: a folder, json/frame_NNNNN.json and gt_mask/ PNGs."
    )
    out: Uri = Field(
        description="Where to publish it: the JSON file (coco) or the folder (ref-lerf); the token must write there."
    )
    overwrite: bool = Field(False, description="Replace an existing output (a ref-lerf folder only if it holds an export).")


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
    n_views: int = Field(description="Views the track has a mask in.")
    few_views: bool = Field(
        description="Seen in fewer views than trackref3d.dataset.FEW_VIEWS: mostly false detections, whatever the agreement."
    )
    certainty_rank: int = Field(
        description="Position in the least-certain-first order (0: least certain; few-view tracks first, then by agreement)."
    )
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
    status: Literal["published", "training"] = Field(
        description="published: queryable; training: a run trains it and no earlier field is published."
    )
    steps: int | None = Field(None, description="Optimiser steps of the published field (from its manifest).")
    training: FieldTraining | None = Field(None, description="The run training this field now, if any.")


class FieldList(BaseModel):
    fields: list[FieldInfo]


class QueryRequest(Strict):
    text: str = Field(min_length=1, max_length=1000, pattern=r"\S")
    view: str = Field(min_length=1, max_length=200)
    threshold: float = Field(0.5, gt=0, lt=1)
    lexicon: Literal["wordnet", "none"] | None = Field(
        None,
        description="Query-time lexical back-off: a word no training text contains is answered through the "
        "trained words WordNet relates it to (default: wordnet).",
    )
    nearest_text: bool = Field(
        True,
        description="Nearest-text back-off: a query that is not a training text is answered by the training "
        "text nearest to it in the text encoder's sentence space (default: on).",
    )


class QueryStats(BaseModel):
    max: float
    mean: float
    pixels: int
    fraction: float


class QueryResolution(BaseModel):
    how: How = Field(
        description="trained (a training text), class (every track a class phrase names), relation (the "
        "track a relational phrase with a generic head picks), nearest (the nearest training text), lexical "
        "(the lexical variants) or as-is."
    )
    answers: list[str] = Field(description="The trained texts the field ran; their maximum answers the query.")
    tracks: list[int] = Field(description="The tracks a class or relation named (else empty).")
    rule: str | None = Field(description="What matched a class or relation, in words (else null).")


class QueryResult(BaseModel):
    field: str
    text: str
    view: str
    threshold: float
    width: int
    height: int
    stats: QueryStats
    resolved: QueryResolution
    calibration: Literal["field", "constant"] = Field(
        description="Where the logit offset came from: the field's own calibration, chosen when it was trained, "
        "or the constant that fields trained before that get."
    )
    logit_offset: float = Field(description="The offset added to the field's rendered logits before the threshold.")
    mask_png: str = Field(description="The binary mask (probability >= threshold) as a base64 PNG.")
    overlay_png: str = Field(description="The mask over the view's image as a base64 PNG.")
