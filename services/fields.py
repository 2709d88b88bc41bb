"""Text queries against trained referring fields: ``POST /v1/fields/{id}/query``.

A field's id is ``<dataset name>:<scene id>``; its checkpoint is ``<dataset>/_fields/<scene id>/field.pt``
(where ``train`` jobs publish it, :mod:`trackref3d.field.publish`): only a published one (its
``_SUCCESS`` marker beside it) is listed or queried. Loaded predictors are kept (least recently used first out), keyed
by the checkpoint's URI, size and modification time (a retrained field is loaded afresh), one per field
whatever back-off a query asks for (each query passes its own); queries run one at a time, since each uses
every core.
"""

from __future__ import annotations

import base64
import threading
from collections import OrderedDict

import numpy as np

from services.auth import ApiError
from services.scenes import load_scene_dataset, png, view_image
from trackref3d import storage
from trackref3d.dataset.store import field_uri
from trackref3d.errors import TrackRef3DError
from trackref3d.field.publish import PUBLISHED, FieldPaths, FieldState, field_state


def field_id(dataset: str, scene_id: str) -> str:
    return f"{dataset}:{scene_id}"


def parse_field_id(fid: str) -> tuple[str, str]:
    dataset, sep, scene = fid.partition(":")
    if not sep or not dataset or not scene:
        raise ApiError(404, "not_found", f"no field {fid!r} (a field id is <dataset>:<scene id>)")
    return dataset, scene


def trained_scenes(dataset_uri: str, scenes: list[str]) -> list[str]:
    """Those of ``scenes`` with a published field (its ``_SUCCESS`` marker is there)."""
    return [s for s in scenes if storage.exists(FieldPaths.of(field_uri(dataset_uri, s)).marker)]


def field_states(dataset_uri: str, scenes: list[str]) -> dict[str, FieldState]:
    """The :class:`~trackref3d.field.publish.FieldState` of each of ``scenes`` that has a published field
    or a live run training one."""
    out = {}
    for s in scenes:
        state = field_state(field_uri(dataset_uri, s))
        if state.status == PUBLISHED or state.training:
            out[s] = state
    return out


def training_of(scene_id: str, state: FieldState) -> dict | None:
    """The API's ``FieldTraining`` of a live run on ``state``'s field (None without one)."""
    if not state.training or state.progress is None:
        return None
    p = state.progress
    phase = p.get("phase") if p.get("phase") in ("prepare", "train") else "train"
    step, total, epoch = int(p.get("step") or 0), int(p.get("total_steps") or 0), float(p.get("epoch") or 0.0)
    return {"scene_id": scene_id, "phase": phase, "step": step, "total_steps": total, "epoch": epoch}


class FieldQueries:
    """Loaded predictors (at most ``size``) and the query itself."""

    def __init__(self, size: int = 4):
        self.size = size
        self._loaded: OrderedDict[tuple, object] = OrderedDict()
        self._lock = threading.Lock()  # one load or query at a time: each takes every core

    def _predictor(self, uri: str):
        """The predictor of the field at ``uri``, loaded once for every back-off setting (queries choose theirs)."""
        from trackref3d.field import load_predictor

        try:
            key = (uri, *storage.version(uri))
        except TrackRef3DError:
            raise ApiError(404, "not_found", f"no trained field at {uri}") from None
        if key in self._loaded:
            self._loaded.move_to_end(key)
            return self._loaded[key]
        try:
            predictor = load_predictor(uri, device="cpu")
        except TrackRef3DError as exc:
            raise ApiError(422, "unusable_field", str(exc)) from None
        self._loaded[key] = predictor
        while len(self._loaded) > self.size:
            self._loaded.popitem(last=False)
        return predictor

    def query(
        self,
        fid: str,
        dataset_uri: str,
        scene_id: str,
        text: str,
        view: str,
        threshold: float,
        lexicon: str | None = None,
        nearest_text: bool = True,
    ) -> dict:
        """The mask of ``text`` in ``view``: base64 PNGs (mask, overlay), probability stats and how the text
        was resolved (``lexicon``: the query-time lexical back-off, None for the default; ``nearest_text``:
        the nearest-text back-off)."""
        ds = load_scene_dataset(dataset_uri, scene_id)
        if not trained_scenes(dataset_uri, [scene_id]):
            raise ApiError(404, "not_found", f"no published field {fid!r} (GET /v1/fields lists them)")
        with self._lock:
            predictor = self._predictor(field_uri(dataset_uri, scene_id))
            cameras = {v.view_id: v.camera for v in predictor.scene.views}
            if view not in cameras:
                ids = sorted(cameras)
                raise ApiError(
                    404,
                    "not_found",
                    f"scene {scene_id!r} has no view {view!r} ({len(ids)} views: {', '.join(ids[:3])} ... {ids[-1]})",
                )
            use_lexicon = None if lexicon is None else lexicon != "none"
            prob = predictor.predict(cameras[view], [text], lexicon=use_lexicon, nearest_text=nearest_text)[0]
            (resolved,) = predictor.resolve([text], lexicon=use_lexicon, nearest_text=nearest_text)
            calibration, offset = predictor.calibration, predictor.logit_offset
        mask = prob >= threshold
        try:
            base = view_image(ds, view)
        except ApiError:  # a view of the scene that the dataset does not list: no picture under the mask
            base = np.zeros((*mask.shape, 3), np.uint8)
        if base.shape[:2] != mask.shape:
            base = np.zeros((*mask.shape, 3), np.uint8)
        shown = base.astype(np.float32) * 0.45
        shown[mask] = 0.35 * base[mask] + 0.65 * np.array([255, 60, 40], np.float32)
        return {
            "field": fid,
            "text": text,
            "view": view,
            "threshold": threshold,
            "width": int(mask.shape[1]),
            "height": int(mask.shape[0]),
            "stats": {
                "max": float(prob.max()),
                "mean": float(prob.mean()),
                "pixels": int(mask.sum()),
                "fraction": float(mask.mean()),
            },
            "resolved": {
                "how": resolved.how,
                "answers": list(resolved.answers),
                "tracks": list(resolved.tracks),
                "rule": resolved.rule,
            },
            "calibration": calibration,
            "logit_offset": float(offset),
            "mask_png": base64.b64encode(png(mask.astype(np.uint8) * 255)).decode(),
            "overlay_png": base64.b64encode(png(np.clip(shown, 0, 255).astype(np.uint8))).decode(),
        }
