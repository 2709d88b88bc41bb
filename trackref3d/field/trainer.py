"""Training a referring field on a consensus dataset: :class:`Trainer` and :func:`train_field`.

One epoch goes over every (training view, text) pair once: each view's texts are shuffled and
cut into batches of ``texts_per_step``, and the batches of all views are shuffled. A step
renders every text's responses through the view's cached contributions and minimises
``BCE + lambda * L_con`` (:mod:`trackref3d.field.losses`). A full-image step embeds the
Gaussians visible in its view; a step that samples pixels (``pixels_per_step``, square patches
on views with more than ``max_gaussians_per_step`` kept Gaussians, or random pixels of images
larger than ``max_pixels_per_step``) reads only those pixels' contribution rows and embeds only
the Gaussians that reach them, so its cost follows the pixels sampled, not the view. Views train
at the working resolution ``train_size``, at most ``max_views`` of them (:class:`TrainConfig`).

Determinism: the initialisation is seeded, the order of an epoch is a function of
``(seed, epoch)`` and the pixels sampled at a step of ``(seed, step)``, so a run resumed from a
checkpoint continues exactly as if it had not stopped (on CPU; CUDA kernels may differ).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from trackref3d.dataset.records import ConsensusDataset
from trackref3d.errors import ConfigError
from trackref3d.field.calibrate import spaced
from trackref3d.field.config import TrainConfig
from trackref3d.field.losses import contrastive_loss, positive_pairs, segmentation_loss, select_top, top_ratio
from trackref3d.field.model import ReferringField
from trackref3d.field.texts import TrainingTexts, ViewTargets, encode_words, training_texts
from trackref3d.field.views import ViewCache, patch_pixels
from trackref3d.perception.base import select_device
from trackref3d.scene.camera import Camera
from trackref3d.scene.scene import Scene

#: Keys of ``View.metadata`` that mark a view as held out (SynthRef writes ``synthref_split``).
SPLIT_KEYS = ("synthref_split", "split")
Progress = Callable[[str, int, int, dict], None]


def train_view_ids(scene: Scene, ds: ConsensusDataset, views: Sequence[str] | None = None) -> list[str]:
    """The dataset's views to train on: ``views`` if given, else every view of the dataset that
    the scene does not mark as a test view (``metadata["synthref_split"|"split"] == "test"``)."""
    known = {v.view_id for v in ds.views}
    if views is not None:
        unknown = [v for v in views if v not in known]
        if unknown:
            raise ConfigError("views", f"not views of dataset {ds.name}/{ds.scene_id}: {', '.join(map(str, unknown[:5]))}")
        return list(dict.fromkeys(views))
    out = []
    for v in ds.views:
        try:
            meta = scene.view(v.view_id).metadata
        except KeyError:
            raise ConfigError(scene.uri, f"the scene has no view {v.view_id!r}, which the dataset labels") from None
        if not any(str(meta.get(k, "")).lower() == "test" for k in SPLIT_KEYS):
            out.append(v.view_id)
    return out


def training_camera(camera: Camera, train_size: int | None) -> Camera:
    """``camera`` at the working resolution of training: scaled to a long side of ``train_size``
    pixels (never up; None: as it is)."""
    return camera if train_size is None else camera.fit(train_size)


def encoder_spec(encoder, given: str | None = None) -> str:
    """A spec string that rebuilds ``encoder`` (``given`` when it was built from one)."""
    if given is not None:
        return given
    cfg: dict[str, Any] = getattr(encoder, "config", lambda: {})() or {}
    name = cfg.get("name") or getattr(encoder, "name", None)
    if name is None:
        raise ConfigError("text_encoder", f"cannot record {type(encoder).__name__} in a checkpoint: it has no name")
    spec = name if name == "minilm" or not cfg.get("path") else f"{name}:{cfg['path']}"
    return f"{spec}?max_length={cfg['max_length']}" if cfg.get("max_length") else spec


class Trainer:
    """Trains a :class:`ReferringField` for one scene.

    Args:
        dataset: the scene's consensus dataset.
        scene: the scene, with its Gaussians (the dataset's ``scene_hash`` must match it).
        config: the hyper-parameters.
        views: training view ids (default: :func:`train_view_ids`).
        device: ``cpu``, ``cuda``, ... (default: CUDA when available).
        encoder: a built text encoder (default: built from ``config.text_encoder``).
        cache_uri: folder for the per-view contribution lists (reused across runs), or None.
        dataset_version: what the checkpoint records about the dataset (uri, content hash, schema).
        check_scene: compare the scene's content hash with the dataset's.
    """

    def __init__(
        self,
        dataset: ConsensusDataset,
        scene: Scene,
        config: TrainConfig | None = None,
        *,
        views: Sequence[str] | None = None,
        device: str | None = None,
        encoder=None,
        cache_uri: str | None = None,
        dataset_version: dict | None = None,
        check_scene: bool = True,
    ) -> None:
        self.config = config = config or TrainConfig()
        if scene.gaussians is None:
            raise ConfigError(scene.uri, "the scene has no 3DGS model: a referring field needs its Gaussians")
        if check_scene and dataset.scene_hash != scene.content_hash():
            raise ConfigError(
                scene.uri, f"is not the scene dataset {dataset.name}/{dataset.scene_id} was labelled on (content hashes differ)"
            )
        self.device, _ = select_device(device, where="device")
        self.dataset, self.scene = dataset, scene
        self.dataset_version = dict(dataset_version or {"name": dataset.name, "scene_id": dataset.scene_id})
        self.view_ids = train_view_ids(scene, dataset, views)
        if views is None and config.max_views is not None and len(self.view_ids) > config.max_views:
            self.view_ids = spaced(self.view_ids, config.max_views)
        self.cameras = {vid: training_camera(scene.view(vid).camera, config.train_size) for vid in self.view_ids}
        sizes = {vid: (c.height, c.width) for vid, c in self.cameras.items()}
        self.data: TrainingTexts = training_texts(
            dataset, self.view_ids, config.objective, aliases=config.aliases, sizes=sizes, min_views=config.min_track_views
        )
        for v in self.data.views:
            v.masks, v.membership = v.masks.to(self.device), v.membership.to(self.device)
        self.encoder = encoder if encoder is not None else _load_encoder(config.text_encoder, self.device)
        self.encoder_spec = encoder_spec(self.encoder, None if encoder is not None else config.text_encoder)
        self.words = encode_words(self.encoder, self.data.texts, sentence_token=config.sentence_token, device=self.device)
        self.incidence = self.data.incidence.to(self.device)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            model = ReferringField(
                scene.gaussians.means,
                int(self.words.features.shape[2]),
                feature_dim=config.feature_dim,
                width=config.width,
                hidden=config.hidden,
                attn_dim=config.attn_dim,
            )
        self.model = model.to(self.device)
        # Fused: one kernel per parameter instead of a dozen passes over every Gaussian's feature
        # (Adam updates all N rows each step; 5x less time at a million Gaussians on CPU).
        self.optimizer = torch.optim.Adam(
            [
                {"params": [self.model.features], "lr": config.feature_lr},
                {"params": self.model.mlp_parameters(), "lr": config.mlp_lr},
            ],
            fused=True,
        )
        self.cache = ViewCache(scene.gaussians.to(self.device), cache_uri, config.weight_share, k=config.max_contributors)
        b = config.texts_per_step
        self.steps_per_epoch = sum(math.ceil(len(v.text_ids) / b) for v in self.data.views)
        self.step = 0
        self.history: list[dict] = []
        self._epoch_chunks: tuple[int, list] | None = None
        self._seen = torch.zeros(self.model.num_gaussians, dtype=torch.bool, device=self.device)
        self._seen_views: dict[str, int] = {}  # view -> its kept Gaussians
        #: The field's calibration record (:mod:`trackref3d.field.calibrate`) once :meth:`calibrate` ran.
        self.calibration: dict | None = None

    @property
    def total_steps(self) -> int:
        """``epochs`` passes, at most ``max_steps``."""
        steps = self.config.epochs * self.steps_per_epoch
        return steps if self.config.max_steps is None else min(steps, self.config.max_steps)

    @property
    def epoch(self) -> float:
        return self.step / self.steps_per_epoch

    # ---- data
    def prepare(self, progress: Progress | None = None) -> float:
        """Compute (or find in the cache) every training view's contributions and store them,
        one view in memory at a time; returns seconds. Also records which Gaussians each view reaches."""
        t0 = time.perf_counter()
        views = self.data.views
        for i, v in enumerate(views):
            self._note_seen(v.view_id, self.cache.prepare(self.cameras[v.view_id]))
            if progress:
                progress("contributions", i + 1, len(views), {"computed": self.cache.computed})
        return time.perf_counter() - t0

    def _note_seen(self, view_id: str, visible: torch.Tensor) -> None:
        if view_id not in self._seen_views:
            self._seen[visible.to(self.device)] = True
            self._seen_views[view_id] = len(visible)

    def seen(self) -> torch.Tensor:
        """(N,) bool: Gaussians visible in at least one training view (what training reached)."""
        for v in self.data.views:
            if v.view_id not in self._seen_views:
                self._note_seen(v.view_id, self.cache.prepare(self.cameras[v.view_id]))
        return self._seen.clone()

    def chunks(self, epoch: int) -> list[tuple[int, torch.Tensor]]:
        """The epoch's steps: (index into the training views, rows of that view's texts)."""
        if self._epoch_chunks is not None and self._epoch_chunks[0] == epoch:
            return self._epoch_chunks[1]
        rng = np.random.default_rng([self.config.seed, epoch])
        out = []
        for i, v in enumerate(self.data.views):
            order = rng.permutation(len(v.text_ids))
            for s in range(0, len(order), self.config.texts_per_step):
                out.append((i, torch.from_numpy(order[s : s + self.config.texts_per_step].copy())))
        out = [out[j] for j in rng.permutation(len(out))]
        self._epoch_chunks = (epoch, out)
        return out

    def _pixels(self, targets_of: ViewTargets, rows: torch.Tensor) -> torch.Tensor | None:
        """(S,) ascending pixels the step trains on, or None for the whole image (``TrainConfig``:
        ``pixels_per_step``, ``max_gaussians_per_step``, ``max_pixels_per_step``)."""
        cfg = self.config
        camera = self.cameras[targets_of.view_id]
        num_pixels = camera.width * camera.height
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + self.step)
        if cfg.pixels_per_step is None and cfg.max_gaussians_per_step is not None:
            if targets_of.view_id not in self._seen_views:
                self._note_seen(targets_of.view_id, self.cache.prepare(camera))
            if self._seen_views[targets_of.view_id] > cfg.max_gaussians_per_step:
                return self._patches(camera, targets_of, rows, g, cfg.max_gaussians_per_step)
        n = cfg.pixels_per_step if cfg.pixels_per_step is not None else cfg.max_pixels_per_step
        if n is None or n >= num_pixels:
            return None
        return torch.randperm(num_pixels, generator=g)[:n].sort().values.to(self.device)

    def _patches(
        self, camera, targets_of: ViewTargets, rows: torch.Tensor, g: torch.Generator, max_gaussians: int
    ) -> torch.Tensor:
        """Patch pixels of a step (``max_gaussians``: ``TrainConfig.max_gaussians_per_step``): centres
        alternate between a random target pixel of each text of the step (any pixel for a text absent
        from the view) and a random pixel of the image."""
        num_pixels = camera.width * camera.height
        weights = (targets_of.targets(rows) >= 0.5).to(torch.float32).cpu()
        weights[weights.sum(dim=1) == 0] = 1.0
        on_targets = torch.multinomial(weights, 1, generator=g).squeeze(1)
        anywhere = torch.randint(0, num_pixels, (len(rows),), generator=g)
        centres = torch.stack([on_targets, anywhere], dim=1).reshape(-1).numpy()
        pixels = patch_pixels(self.cache.stored(camera), centres, self.config.patch_size, max_gaussians)
        return torch.from_numpy(pixels).to(self.device)

    def _drop_words(self, mask: torch.Tensor) -> torch.Tensor:
        """``mask`` with each word dropped with probability ``word_dropout`` (one kept per text), seeded by the step."""
        g = torch.Generator().manual_seed(self.config.seed * 1_000_003 + self.step + 500_009)
        keep = torch.rand(mask.shape, generator=g).to(mask.device) >= self.config.word_dropout
        kept = mask & keep
        empty = ~kept.any(dim=1)
        if bool(empty.any()):  # keep the first word of a text that lost them all
            first = torch.zeros_like(mask)
            first[:, 0] = True
            kept = torch.where(empty[:, None], mask & first, kept)
        return kept

    # ---- training
    def train_step(self) -> dict:
        """One optimiser step; returns its loss terms (floats)."""
        cfg = self.config
        view_index, rows = self.chunks(self.step // self.steps_per_epoch)[self.step % self.steps_per_epoch]
        targets_of = self.data.views[view_index]
        camera = self.cameras[targets_of.view_id]
        rows = rows.to(self.device)
        ids = targets_of.text_ids.to(self.device)[rows]
        words, mask = self.words.batch(ids)
        if cfg.word_dropout > 0:
            mask = self._drop_words(mask)
        texts = self.model.encode_texts(words, mask)
        pixels = self._pixels(targets_of, rows)
        if pixels is None:
            view = self.cache.get(camera)
            index, dropped = view.visible, view.local.dropped
            resp = self.model.responses(texts, index)
            logits = view.render(resp.r)
            target = targets_of.targets(rows)
        else:
            # The BCE at the sampled pixels depends only on the Gaussians that reach them: embedding
            # those alone gives the BCE and gradients of embedding the whole view (f_q's top share
            # is taken among them too).
            sampled = self.cache.sample(camera, pixels)
            index, dropped = sampled.reach, sampled.dropped
            resp = self.model.responses(texts, index)
            logits = sampled.render(resp.r)
            target = targets_of.targets(rows, pixels)
        seg = segmentation_loss(logits, target, cfg.pos_weight)
        ratio = top_ratio(self.step, cfg.ratio_start, cfg.ratio_decay, cfg.ratio_every, cfg.ratio_floor)
        if cfg.lambda_con > 0 and len(index):
            fq = self.model.query_features(resp, texts, select_top(resp.r, ratio))
            con = contrastive_loss(fq, texts.embedding, positive_pairs(self.incidence[ids]), cfg.tau)
        else:
            con = seg.new_zeros(())
        loss = seg + cfg.lambda_con * con
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        loss, seg, con = loss.detach(), seg.detach(), con.detach()
        self.optimizer.step()
        self.step += 1
        record = {
            "step": self.step,
            "loss": loss.item(),
            "seg": seg.item(),
            "con": con.item(),
            "ratio": ratio,
            "texts": int(len(ids)),
            "gaussians": int(len(index)),
            "pixels": camera.width * camera.height if pixels is None else int(len(pixels)),
        }
        if cfg.max_contributors is not None:
            record["dropped"] = float(dropped.mean()) if len(dropped) else 0.0
        self.history.append(record)
        return record

    def run(self, steps: int | None = None, progress: Progress | None = None) -> list[dict]:
        """Train ``steps`` more steps (default: to the end of ``config.epochs``); returns their records."""
        end = self.total_steps if steps is None else self.step + int(steps)
        end = max(self.step, end)
        out = []
        self.model.train()
        while self.step < end:
            rec = self.train_step()
            out.append(rec)
            if progress:
                progress("train", self.step, max(end, self.total_steps), rec)
        return out

    def calibrate(self) -> dict:
        """Choose the field's logit offset on its training texts and views (:func:`~trackref3d.field.calibrate.fit_field`),
        keep it as :attr:`calibration` (checkpoints record it) and return it."""
        from trackref3d.field.calibrate import fit_field
        from trackref3d.field.postprocess import constant_offset

        state = {"config": self.config.to_dict(), "texts": list(self.data.texts)}
        fallback = constant_offset(self.config.pos_weight)
        # the lists training stored are complete (a weight share only marks the Gaussians it keeps)
        args = (self.model, self.encoder, self.scene, state, self.data, self.cameras, self.device, fallback)
        self.calibration = fit_field(*args, self.cache)
        return self.calibration

    # ---- checkpoints
    def state_dict(self) -> dict:
        from trackref3d.field.checkpoint import trainer_state

        return trainer_state(self)

    def load_state_dict(self, state: dict, where: str = "checkpoint") -> None:
        from trackref3d.field.checkpoint import restore_trainer

        restore_trainer(self, state, where)

    def save(self, uri: str) -> None:
        from trackref3d.field.checkpoint import save_checkpoint

        save_checkpoint(uri, self.state_dict())


def _load_encoder(spec: str, device):
    from trackref3d.perception.registry import load_text_encoder

    return load_text_encoder(spec, device=str(device))


def train_field(
    dataset_uri: str,
    out_uri: str | None = None,
    config: TrainConfig | None = None,
    *,
    scene_uri: str | None = None,
    views: Sequence[str] | None = None,
    device: str | None = None,
    encoder=None,
    cache_uri: str | None = None,
    resume: bool = False,
    progress: Progress | None = None,
) -> Trainer:
    """Read a consensus dataset and its scene from any storage URIs, train, and publish the field at ``out_uri``.

    ``scene_uri`` defaults to the scene the dataset records. Training writes its checkpoint after
    every epoch to the staging folder beside ``out_uri`` (:mod:`trackref3d.field.publish`), and the
    finished field is published at ``out_uri`` atomically, replacing one already there; until then
    that one stays published. With ``resume``, training continues the staged checkpoint of an
    interrupted run, else the field at ``out_uri`` (its configuration wins, except ``epochs`` and
    ``max_steps`` from ``config`` when given); without, a staged run is discarded. ``out_uri`` None
    saves nothing. Once trained, the field's logit offset is chosen (:meth:`Trainer.calibrate`) and
    published with it. Returns the trainer.
    """
    from trackref3d import storage
    from trackref3d.field.checkpoint import load_checkpoint
    from trackref3d.field.publish import FieldPaths, discard_staging, field_manifest, publish_field, write_progress
    from trackref3d.scene.scene import load_scene

    t_start = time.perf_counter()
    state, source = None, None
    paths = FieldPaths.of(out_uri) if out_uri is not None else None
    if paths is not None and resume:
        source = next((u for u in (paths.staged, paths.field) if storage.exists(u)), None)
    elif paths is not None:
        discard_staging(paths.field)
    if source is not None:
        state = load_checkpoint(source)
        saved = TrainConfig.from_dict(state["config"], where=source)
        length = config if config else saved
        config = TrainConfig.from_dict({**saved.to_dict(), "epochs": length.epochs, "max_steps": length.max_steps})
    ds, version = _read_dataset(dataset_uri)
    scene_uri = scene_uri or ds.scene_uri
    if not scene_uri:
        raise ConfigError(dataset_uri, "the dataset does not record its scene's location: pass the scene URI")
    scene = load_scene(scene_uri)
    trainer = Trainer(
        ds, scene, config, views=views, device=device, encoder=encoder, cache_uri=cache_uri, dataset_version=version
    )
    if state is not None and source is not None:
        trainer.load_state_dict(state, where=source)
    report = progress
    if paths is not None:
        report = _recording(paths.field, trainer, progress)
        write_progress(paths.field, "prepare", trainer.step, trainer.total_steps, trainer.epoch, None)
    t_prepare = time.perf_counter()
    trainer.prepare(report)
    t_train = time.perf_counter()
    while trainer.step < trainer.total_steps:
        epoch_end = (trainer.step // trainer.steps_per_epoch + 1) * trainer.steps_per_epoch
        trainer.run(min(epoch_end, trainer.total_steps) - trainer.step, report)
        if paths is not None:
            trainer.save(paths.staged)
            last = trainer.history[-1]["loss"] if trainer.history else None
            write_progress(paths.field, "train", trainer.step, trainer.total_steps, trainer.epoch, last)
    t_calibrate = time.perf_counter()
    trainer.calibrate()
    if paths is not None:
        trainer.save(paths.staged)  # the finished field, with its calibration
        t_end = time.perf_counter()
        timings = {
            "prepare": t_train - t_prepare,
            "train": t_calibrate - t_train,
            "calibrate": t_end - t_calibrate,
            "total": t_end - t_start,
        }
        publish_field(paths.field, field_manifest(trainer, timings, storage.read_bytes(paths.staged)))
    return trainer


def _read_dataset(dataset_uri: str) -> tuple[ConsensusDataset, dict]:
    """The dataset at ``dataset_uri`` and what a checkpoint records of it (URI, name, schema version, content hash)."""
    from trackref3d import storage
    from trackref3d.dataset.store import read_dataset, read_manifest

    dataset_uri = storage.normalize(dataset_uri)
    ds = read_dataset(dataset_uri)
    manifest = read_manifest(dataset_uri)
    version = {
        "uri": dataset_uri,
        "name": ds.name,
        "scene_id": ds.scene_id,
        "schema_version": manifest["schema_version"],
        "content_hash": manifest["content_hash"],
    }
    return ds, version


def calibrate_published(
    field_uri: str,
    *,
    dataset_uri: str | None = None,
    scene_uri: str | None = None,
    device: str | None = None,
    encoder=None,
) -> dict:
    """The calibration record (:mod:`trackref3d.field.calibrate`) of the published field at ``field_uri``,
    computed from its checkpoint and training dataset as training computes it at its end (for a field
    trained before training did; nothing is written). The dataset and scene default to those the
    checkpoint records; ConfigError when they are not the ones it was trained on."""
    from trackref3d.field.publish import load_published
    from trackref3d.scene.scene import load_scene

    state = load_published(field_uri)
    ds, version = _read_dataset(dataset_uri or state["dataset"]["uri"])
    scene = load_scene(scene_uri or state["scene"]["uri"])
    config = TrainConfig.from_dict(state["config"], where=field_uri)
    with torch.random.fork_rng(devices=[]):  # loading a checkpoint restores its generator state
        trainer = Trainer(ds, scene, config, views=state["views"], device=device, encoder=encoder, dataset_version=version)
        trainer.load_state_dict(state, where=field_uri)
    return trainer.calibrate()


def _recording(uri: str, trainer: Trainer, progress: Progress | None) -> Progress:
    """``progress``, also rewriting the staged run's progress.json at most every ``HEARTBEAT_S`` seconds."""
    from trackref3d.field.publish import write_progress
    from trackref3d.liveness import HEARTBEAT_S

    written = [time.monotonic()]

    def report(stage: str, done: int, total: int, record: dict) -> None:
        if progress is not None:
            progress(stage, done, total, record)
        now = time.monotonic()
        if now - written[0] >= HEARTBEAT_S:
            written[0] = now
            phase = "train" if stage == "train" else "prepare"
            write_progress(uri, phase, trainer.step, trainer.total_steps, trainer.epoch, record.get("loss"))

    return report
