"""Per-view contribution lists restricted to the Gaussians visible in the view, stored per view.

The field's forward pass (MLPs, attention) is the expensive part of a training step, and only
the Gaussians that contribute to a view's pixels matter for its render. :class:`ViewCache`
keeps, per view, the complete contribution lists (:func:`trackref3d.render.contributions`)
re-indexed to that view's visible Gaussians.

A real view (960x720 px over a million Gaussians) holds about 25M entries (300 MB), so lists
are never all in memory: every view is written once as raw arrays (:class:`StoredView`, one
folder per view) and memory-mapped, a step that samples pixels gathers only their rows
(:class:`SampledView`: the pages those rows live on are all that is read), and whole views in
memory (:class:`VisibleView`, for full-image steps and queries) are an LRU bounded in bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import weakref
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from trackref3d import storage
from trackref3d.errors import FormatError
from trackref3d.render import Contributions, contributions
from trackref3d.render.cached import weighted_sum
from trackref3d.render.csr import offsets_from_counts, rows_of
from trackref3d.scene.camera import Camera
from trackref3d.scene.gaussians import GaussianCloud

#: The per-view layout's name and version (``meta.json`` of every stored view).
LAYOUT = "trackref3d.view-lists"
LAYOUT_VERSION = 1
#: Arrays of a stored view: name -> dtype (``ids`` index into ``visible``).
ARRAYS = {
    "visible": np.int64,
    "offsets": np.int64,
    "ids": np.int32,
    "weights": np.float32,
    "transmittance": np.float32,
    "dropped": np.float32,
}
#: Whole views kept in memory by default (bytes): every SynthRef view (160x120, about 8 MB
#: each) of a scene, or two 960x720 views of a million Gaussians.
MAX_BYTES = 2**30
#: Memory-mapped views kept open (their touched pages count as resident memory).
MAX_OPEN = 4


@dataclass
class VisibleView:
    """One view's contributions over its visible Gaussians.

    Attributes:
        visible: (n,) int64 ids (into the scene's cloud) of the Gaussians with any weight in the view, ascending.
        local: the view's :class:`Contributions` with ids re-indexed into ``visible`` (``num_gaussians == n``).
    """

    visible: Tensor
    local: Contributions

    @property
    def width(self) -> int:
        return self.local.width

    @property
    def height(self) -> int:
        return self.local.height

    @property
    def nbytes(self) -> int:
        c = self.local
        tensors = (self.visible, c.offsets, c.ids, c.weights, c.transmittance, c.dropped)
        return sum(int(t.numel() * t.element_size()) for t in tensors)

    def render(self, values: Tensor, pixels: Tensor | None = None) -> Tensor:
        """(n, T) per-visible-Gaussian values -> (T, H*W) (or (T, S) at ``pixels``), no background term."""
        out = self.local.render(values, pixels=pixels)
        return out.reshape(-1, values.shape[1]).T

    @classmethod
    def from_contributions(cls, c: Contributions, weight_share: float = 1.0) -> VisibleView:
        """Re-index ``c`` to its visible Gaussians.

        ``weight_share < 1`` keeps only the fewest Gaussians that hold that share of the view's
        total blend weight (heaviest first) and drops the other Gaussians' entries: a training
        approximation (0.999 leaves about a fifth of a SynthRef view's Gaussians out, their
        weight is 0.1 % of the image's).
        """
        ids, weights, offsets = c.ids, c.weights, c.offsets
        keep_g = heaviest(c, weight_share)
        if keep_g is not None:
            keep = keep_g[ids]
            rows = rows_of(offsets)[keep]
            offsets = offsets_from_counts(torch.bincount(rows, minlength=c.num_pixels))
            ids, weights = ids[keep], weights[keep]
        visible, local_ids = torch.unique(ids, sorted=True, return_inverse=True)
        local = Contributions(
            c.width, c.height, int(len(visible)), offsets, local_ids.to(torch.int64), weights, c.transmittance, c.dropped, c.k
        )
        return cls(visible, local)

    def kept(self, keep: Tensor) -> VisibleView:
        """The view without the entries of the Gaussians where (n,) bool ``keep`` is False.

        With ``keep = heaviest(c, share)[visible]`` of the complete view of ``c`` it equals
        ``from_contributions(c, share)`` exactly.
        """
        c = self.local
        keep_e = keep[c.ids]
        rows = rows_of(c.offsets)[keep_e]
        offsets = offsets_from_counts(torch.bincount(rows, minlength=c.num_pixels))
        local_ids = (torch.cumsum(keep.to(torch.int64), 0) - 1)[c.ids[keep_e]]
        visible = self.visible[keep]
        return VisibleView(
            visible,
            Contributions(
                c.width, c.height, int(len(visible)), offsets, local_ids, c.weights[keep_e], c.transmittance, c.dropped, c.k
            ),
        )


def heaviest(c: Contributions, weight_share: float) -> Tensor | None:
    """(N,) bool: the fewest Gaussians holding ``weight_share`` of the view's blend weight
    (heaviest first); None when that is every Gaussian with an entry (``weight_share`` 1)."""
    if not 0 < weight_share <= 1:
        raise ValueError(f"weight_share must be in (0, 1], got {weight_share}")
    if weight_share == 1 or not len(c.ids):
        return None
    total = torch.zeros(c.num_gaussians, dtype=torch.float64, device=c.ids.device).index_add_(0, c.ids, c.weights.double())
    order = torch.argsort(total, descending=True)
    cum = torch.cumsum(total[order], 0)
    n_keep = int(torch.searchsorted(cum, weight_share * cum[-1])) + 1
    keep = torch.zeros(c.num_gaussians, dtype=torch.bool, device=c.ids.device)
    keep[order[:n_keep]] = True
    return keep


@dataclass
class SampledView:
    """The contribution rows of some pixels of a view, over the Gaussians that reach those pixels.

    Attributes:
        pixels: (S,) int64 flat pixel indices ``y * width + x``.
        reach: (m,) int64 ids (into the scene's cloud) of the Gaussians with an entry in those rows, ascending.
        offsets: (S + 1,) int64 row offsets; ids: (E,) int64 entries' Gaussians as indices into ``reach``;
        weights: (E,) float32 blend weights; transmittance: (S,) float32 background weight of each row;
        dropped: (S,) float32 weight a cap ``k`` left out of each row (zeros for complete lists).
    """

    pixels: Tensor
    reach: Tensor
    offsets: Tensor
    ids: Tensor
    weights: Tensor
    transmittance: Tensor
    dropped: Tensor

    def render(self, values: Tensor) -> Tensor:
        """(m, T) values of the ``reach`` Gaussians -> (T, S), no background term (differentiable)."""
        if values.shape[0] != len(self.reach):
            raise ValueError(f"values has {values.shape[0]} rows, {len(self.reach)} Gaussians reach the sampled pixels")
        return weighted_sum(self.offsets, self.ids, self.weights, values, len(self.reach)).T


@dataclass
class StoredView:
    """One view's lists as stored: numpy arrays, memory-mapped from the view's folder.

    Attributes:
        width, height: image size; k: the lists' cap (None: complete).
        arrays: the :data:`ARRAYS` of every visible Gaussian (``ids`` index into ``visible``;
            ``offsets`` has ``P + 1`` rows).
        keep: optional (n,) bool over ``visible``: the Gaussians a weight share keeps (the others'
            entries are left out of :meth:`full` and :meth:`sample`).
    """

    width: int
    height: int
    k: int | None
    arrays: dict[str, np.ndarray]
    keep: np.ndarray | None = None

    @property
    def visible(self) -> np.ndarray:
        """(n,) int64 ids of the Gaussians the view keeps, ascending."""
        vis = np.asarray(self.arrays["visible"])
        return vis if self.keep is None else vis[self.keep]

    def full(self, device, where: str = "view") -> VisibleView:
        """The whole view read into memory (checks every id)."""
        a = self.arrays
        n = len(a["visible"])
        ids = np.asarray(a["ids"])
        if len(ids) and (int(ids.min()) < 0 or int(ids.max()) >= n):
            raise FormatError(where, f"corrupt view lists: ids outside [0, {n})")

        def t(name, dtype=None):
            return torch.from_numpy(np.array(a[name], dtype=dtype or ARRAYS[name])).to(device)

        local = Contributions(
            self.width, self.height, n, t("offsets"), t("ids", np.int64), t("weights"), t("transmittance"), t("dropped"), self.k
        )
        view = VisibleView(t("visible"), local)
        return view if self.keep is None else view.kept(torch.from_numpy(np.array(self.keep)).to(device))

    def sample(self, pixels: Tensor, device, where: str = "view") -> SampledView:
        """The rows of ``pixels`` ((S,) int64, ascending for locality) over the Gaussians reaching them."""
        a = self.arrays
        px = pixels.detach().cpu().numpy().astype(np.int64)
        if len(px) and (px.min() < 0 or px.max() >= self.width * self.height):
            raise ValueError(f"pixel indices must lie in [0, {self.width * self.height})")
        entries, counts, sub = _row_entries(a["offsets"], px)
        ids = np.asarray(a["ids"][entries], dtype=np.int64)
        n = len(a["visible"])
        if len(ids) and (int(ids.min()) < 0 or int(ids.max()) >= n):
            raise FormatError(where, f"corrupt view lists: ids outside [0, {n})")
        if self.keep is not None:  # leave out the entries of the Gaussians the weight share drops
            kept = self.keep[ids]
            rows = np.repeat(np.arange(len(px)), counts)[kept]
            np.cumsum(np.bincount(rows, minlength=len(px)), out=sub[1:])
            entries, ids = entries[kept], ids[kept]
        # Which visible Gaussians the rows touch, and each one's index among them (ascending ids).
        touched = np.zeros(n, dtype=bool)
        touched[ids] = True
        local = np.cumsum(touched, dtype=np.int64) - 1
        reach = np.asarray(a["visible"])[touched]

        def t(x, dtype):
            return torch.from_numpy(np.ascontiguousarray(x, dtype=dtype)).to(device)

        return SampledView(
            pixels.to(device),
            t(reach, np.int64),
            t(sub, np.int64),
            t(local[ids], np.int64),
            t(a["weights"][entries], np.float32),
            t(a["transmittance"][px], np.float32),
            t(a["dropped"][px], np.float32),
        )


def _row_entries(offsets: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(entries, counts, sub)``: the (E,) entry indices of rows ``px`` in order, each row's (S,)
    entry count, and the (S + 1,) offsets of those rows among the entries."""
    starts, ends = offsets[px], offsets[px + 1]
    counts = ends - starts
    sub = np.zeros(len(px) + 1, dtype=np.int64)
    np.cumsum(counts, out=sub[1:])
    return np.repeat(starts - sub[:-1], counts) + np.arange(sub[-1], dtype=np.int64), counts, sub


def patch_pixels(view: StoredView, centres: np.ndarray, size: int, max_gaussians: int) -> np.ndarray:
    """(S,) int64 ascending flat pixels: the union of the leading square patches of ``view`` whose
    pixels' kept Gaussians together number at most ``max_gaussians`` (at least the first patch).

    Patch ``i`` is the ``size`` x ``size`` square around flat pixel ``centres[i]``, moved inside the
    image. Only the rows of the patches are read (memory-mapped lists).
    """
    w, h = view.width, view.height
    a = view.arrays
    touched = np.zeros(len(a["visible"]), dtype=bool)
    reached = 0
    chosen: list[np.ndarray] = []
    for centre in np.asarray(centres, dtype=np.int64).tolist():
        y, x = divmod(centre, w)
        y0, x0 = min(max(y - size // 2, 0), max(h - size, 0)), min(max(x - size // 2, 0), max(w - size, 0))
        pix = (np.arange(y0, min(y0 + size, h))[:, None] * w + np.arange(x0, min(x0 + size, w))[None, :]).ravel()
        ids = np.asarray(a["ids"][_row_entries(a["offsets"], pix)[0]], dtype=np.int64)
        if view.keep is not None:
            ids = ids[view.keep[ids]]
        new = np.unique(ids[~touched[ids]])
        if chosen and reached + len(new) > max_gaussians:
            break
        touched[new] = True
        reached += len(new)
        chosen.append(pix)
    return np.unique(np.concatenate(chosen)) if chosen else np.zeros(0, dtype=np.int64)


def camera_key(camera: Camera) -> str:
    """A short hash of a camera's intrinsics, size and pose (keys the on-disk cache)."""
    return hashlib.sha256(json.dumps(camera.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def write_keep(folder: str, keep: np.ndarray, weight_share: float) -> None:
    """Write (n,) bool ``keep`` (the Gaussians ``weight_share`` keeps) beside the view in ``folder``."""
    tmp = os.path.join(folder, f".keep-{weight_share:.6g}.npy.tmp")
    with open(tmp, "wb") as f:
        np.save(f, np.asarray(keep, dtype=bool))
    os.replace(tmp, os.path.join(folder, keep_name(weight_share)))


def keep_name(weight_share: float) -> str:
    return f"keep-w{weight_share:.6g}.npy"


def write_view(folder: str, view: VisibleView, num_gaussians: int) -> None:
    """Write the complete ``view`` as the :data:`LAYOUT` into local ``folder`` (``meta.json`` last:
    it marks a complete view; the weight shares' keep files of an older view there are removed)."""
    os.makedirs(folder, exist_ok=True)
    c = view.local
    arrays = {
        "visible": view.visible,
        "offsets": c.offsets,
        "ids": c.ids,
        "weights": c.weights,
        "transmittance": c.transmittance,
        "dropped": c.dropped,
    }
    meta_path = os.path.join(folder, "meta.json")
    if os.path.exists(meta_path):
        os.remove(meta_path)
    for name in os.listdir(folder):
        if name.startswith("keep-w"):
            os.remove(os.path.join(folder, name))
    for name, tensor in arrays.items():
        tmp = os.path.join(folder, f".{name}.npy.tmp")
        with open(tmp, "wb") as f:
            np.save(f, tensor.detach().cpu().numpy().astype(ARRAYS[name], copy=False))
        os.replace(tmp, os.path.join(folder, f"{name}.npy"))
    meta = {
        "format": LAYOUT,
        "version": LAYOUT_VERSION,
        "width": c.width,
        "height": c.height,
        "num_gaussians": int(num_gaussians),
        "visible": int(len(view.visible)),
        "entries": int(len(c.ids)),
        "k": c.k,
    }
    with open(meta_path + ".tmp", "w") as f:
        json.dump(meta, f)
    os.replace(meta_path + ".tmp", meta_path)


def open_view(folder: str, num_gaussians: int, size: tuple[int, int], k: int | None = None) -> StoredView:
    """Memory-map the view stored in local ``folder``; :class:`FormatError` when it is incomplete,
    damaged or not of this cloud, size and cap (checks shapes and offsets, not every id)."""
    try:
        with open(os.path.join(folder, "meta.json")) as f:
            meta = json.load(f)
        if meta.get("format") != LAYOUT or meta.get("version") != LAYOUT_VERSION:
            raise FormatError(folder, f"unsupported view lists {meta.get('format')!r} version {meta.get('version')!r}")
        arrays = {}
        for name, dtype in ARRAYS.items():
            path = os.path.join(folder, f"{name}.npy")
            try:
                arr = np.load(path, mmap_mode="r", allow_pickle=False)
            except ValueError:  # an empty array cannot be memory-mapped
                arr = np.load(path, allow_pickle=False)
            if arr.dtype != dtype or arr.ndim != 1:
                raise FormatError(folder, f"{name}.npy is {arr.dtype} {arr.shape}, expected 1-d {np.dtype(dtype)}")
            arrays[name] = arr
        w, h = int(meta["width"]), int(meta["height"])
    except FormatError:
        raise
    except Exception as exc:  # missing files, bad json or npy headers all mean the same here
        raise FormatError(folder, f"not a stored view ({type(exc).__name__}: {exc})") from None
    p, offsets, vis = w * h, arrays["offsets"], arrays["visible"]
    problems = []
    if meta["num_gaussians"] != num_gaussians or (w, h) != tuple(size) or meta["k"] != k:
        problems.append("of another cloud, image size or cap")
    elif len(offsets) != p + 1 or len(arrays["transmittance"]) != p or len(arrays["dropped"]) != p:
        problems.append(f"per-pixel arrays do not have {w}x{h} = {p} rows")
    elif len(arrays["ids"]) != len(arrays["weights"]) or offsets[0] != 0 or offsets[-1] != len(arrays["ids"]):
        problems.append("row offsets do not match the entries")
    elif np.any(np.diff(offsets) < 0):
        problems.append("row offsets decrease")
    elif len(vis) != meta["visible"] or (len(vis) and (vis[0] < 0 or vis[-1] >= num_gaussians or np.any(np.diff(vis) <= 0))):
        problems.append(f"visible ids are not ascending ids in [0, {num_gaussians})")
    if problems:
        raise FormatError(folder, "corrupt view lists: " + "; ".join(problems))
    return StoredView(w, h, meta["k"], arrays)


class ViewCache:
    """Contributions of cameras of one frozen cloud, computed once per camera and stored per view.

    Every view's lists are written once (:func:`write_view`) into a local folder and
    memory-mapped from there. Remote caches (``s3://...``) are mirrored: a view is copied into
    ``local_dir`` (default: a temporary folder) when first needed, and a computed one is
    uploaded. Whole views in memory are an LRU of at most ``max_bytes``; at most ``max_open``
    memory-mapped views stay open.

    Args:
        gaussians: the scene's cloud (its device is where lists are computed and kept).
        cache_uri: optional folder (any storage URI) where lists are stored as
            ``<gaussians hash[:16]>/<camera hash>[-k<k>]/`` and reused across runs
            (a ``<camera hash>.npz`` of :meth:`Contributions.save` found there is reused too).
            Without it, views live in a temporary folder removed with the cache.
        weight_share: see :meth:`VisibleView.from_contributions` (1: complete lists). The
            complete lists are stored, and beside them which Gaussians each weight share keeps
            (``keep-w<share>.npy``), so training and queries share one stored view.
        k: keep each pixel's ``k`` largest weights (:func:`trackref3d.render.contributions`), or None.
        local_dir: the local mirror of a remote ``cache_uri`` (default: a temporary folder).
        max_bytes, max_open: the memory bounds above.
    """

    def __init__(
        self,
        gaussians: GaussianCloud,
        cache_uri: str | None = None,
        weight_share: float = 1.0,
        *,
        k: int | None = None,
        local_dir: str | None = None,
        max_bytes: int = MAX_BYTES,
        max_open: int = MAX_OPEN,
    ) -> None:
        if not 0 < weight_share <= 1:
            raise ValueError(f"weight_share must be in (0, 1], got {weight_share}")
        self.gaussians = gaussians
        self.cache_uri = None if cache_uri is None else storage.normalize(cache_uri)
        self.weight_share = float(weight_share)
        self.k = None if k is None else int(k)
        self.max_bytes, self.max_open = int(max_bytes), max(1, int(max_open))
        self._full: OrderedDict[str, VisibleView] = OrderedDict()
        self._open: OrderedDict[str, StoredView] = OrderedDict()
        self._cloud_key: str | None = None
        self.remote = self.cache_uri is not None and storage.scheme(self.cache_uri) != "file"
        if self.cache_uri is not None and not self.remote:
            self.local_root = self.cache_uri
        elif local_dir is not None:
            self.local_root = storage.normalize(local_dir)
        else:
            self.local_root = tempfile.mkdtemp(prefix="trackref3d-views-")
            weakref.finalize(self, shutil.rmtree, self.local_root, True)
        self.computed = 0  # views whose lists this cache computed (the others were read)

    # ---- where views live
    def _cloud(self) -> str:
        if self._cloud_key is None:
            self._cloud_key = self.gaussians.content_hash()[:16]
        return self._cloud_key

    def _name(self, key: str) -> str:
        return key if self.k is None else f"{key}-k{self.k}"

    def _local(self, key: str) -> str:
        return os.path.join(self.local_root, self._cloud(), self._name(key))

    def _remote(self, key: str) -> str:
        if self.cache_uri is None:  # only a remote cache_uri has remote copies
            raise ValueError("ViewCache without a cache_uri has no remote copies")
        return storage.join(self.cache_uri, self._cloud(), self._name(key))

    def _fetch(self, key: str) -> bool:
        """Copy a remote view into the local mirror; False when the remote has none."""
        remote = self._remote(key)
        if not storage.exists(storage.join(remote, "meta.json")):
            return False
        local = self._local(key)
        os.makedirs(local, exist_ok=True)
        for name in [*(f"{n}.npy" for n in ARRAYS), "meta.json"]:
            with open(os.path.join(local, name), "wb") as f:
                f.write(storage.read_bytes(storage.join(remote, name)))
        return True

    def _upload(self, key: str, names: list[str]) -> None:
        if self.remote:
            for name in names:
                with open(os.path.join(self._local(key), name), "rb") as f:
                    storage.write_bytes(storage.join(self._remote(key), name), f.read())

    def _keep_of(self, key: str, view: StoredView) -> StoredView:
        """``view`` with the Gaussians this cache's weight share keeps (read, or derived once and stored)."""
        if self.weight_share == 1:
            return view
        name = keep_name(self.weight_share)
        path = os.path.join(self._local(key), name)
        if not os.path.exists(path) and self.remote and storage.exists(storage.join(self._remote(key), name)):
            with open(path, "wb") as f:
                f.write(storage.read_bytes(storage.join(self._remote(key), name)))
        keep = None
        if os.path.exists(path):
            try:
                keep = np.load(path, allow_pickle=False)
            except Exception:  # a damaged keep file is derived again
                keep = None
            if keep is not None and (keep.dtype != bool or keep.shape != view.arrays["visible"].shape):
                keep = None
        if keep is None:
            complete = view.full(self.gaussians.device, where=self._local(key))
            c = complete.local
            glob = Contributions(
                c.width,
                c.height,
                len(self.gaussians),
                c.offsets,
                complete.visible[c.ids],
                c.weights,
                c.transmittance,
                c.dropped,
                c.k,
            )
            mask = heaviest(glob, self.weight_share)
            keep = np.ones(len(complete.visible), bool) if mask is None else mask[complete.visible].cpu().numpy()
            write_keep(self._local(key), keep, self.weight_share)
            self._upload(key, [name])
        view.keep = keep
        return view

    def _compute(self, camera: Camera, key: str) -> VisibleView:
        """Lists of ``camera`` (from a ``.npz`` in the cache, else rendered), written to the store."""
        c = None
        if self.cache_uri is not None:
            npz = storage.join(self.cache_uri, self._cloud(), f"{key}.npz")
            if storage.exists(npz):
                try:
                    c = Contributions.load(npz).to(self.gaussians.device)
                except FormatError:
                    c = None  # a damaged entry is recomputed
                size = (camera.width, camera.height)
                if c is not None and (c.num_gaussians != len(self.gaussians) or (c.width, c.height) != size or c.k != self.k):
                    c = None
        if c is None:
            c = contributions(self.gaussians, camera, k=self.k)
            self.computed += 1
        view = VisibleView.from_contributions(c, 1.0)
        mask = heaviest(c, self.weight_share)
        del c
        local = self._local(key)
        write_view(local, view, len(self.gaussians))
        names = [f"{n}.npy" for n in ARRAYS]
        if mask is not None:
            keep = mask[view.visible]
            write_keep(local, keep.cpu().numpy(), self.weight_share)
            names.append(keep_name(self.weight_share))
            view = view.kept(keep)
        self._upload(key, [*names, "meta.json"])
        return view

    def _opened(self, camera: Camera, key: str) -> StoredView | None:
        """The stored view of ``camera`` (fetched from a remote cache), or None when there is none or it is damaged."""
        size = (camera.width, camera.height)
        local = self._local(key)
        if not os.path.exists(os.path.join(local, "meta.json")) and not (self.remote and self._fetch(key)):
            return None
        try:
            return self._keep_of(key, open_view(local, len(self.gaussians), size, self.k))
        except FormatError:
            return None

    # ---- views
    def stored(self, camera: Camera) -> StoredView:
        """The memory-mapped lists of ``camera`` (computed and stored first when missing or damaged)."""
        key = camera_key(camera)
        if key in self._open:
            self._open.move_to_end(key)
            return self._open[key]
        view = self._opened(camera, key)
        if view is None:
            self._compute(camera, key)
            view = self._keep_of(key, open_view(self._local(key), len(self.gaussians), (camera.width, camera.height), self.k))
        self._open[key] = view
        while len(self._open) > self.max_open:
            self._open.popitem(last=False)
        return view

    def get(self, camera: Camera) -> VisibleView:
        """The whole view of ``camera`` in memory (kept in the LRU while it fits ``max_bytes``)."""
        key = camera_key(camera)
        if key in self._full:
            self._full.move_to_end(key)
            return self._full[key]
        view = None
        stored = self._opened(camera, key)
        if stored is not None:
            try:
                view = stored.full(self.gaussians.device, where=self._local(key))
            except FormatError:
                view = None
            del stored
        if view is None:
            self._open.pop(key, None)
            view = self._compute(camera, key)
        self._full[key] = view
        total = sum(v.nbytes for v in self._full.values())
        while len(self._full) > 1 and total > self.max_bytes:
            total -= self._full.popitem(last=False)[1].nbytes
        return view

    def sample(self, camera: Camera, pixels: Tensor) -> SampledView:
        """The rows of ``pixels`` of ``camera``'s view, read from its memory-mapped lists.

        A damaged stored view (ids out of range) is recomputed once."""
        key = camera_key(camera)
        try:
            return self.stored(camera).sample(pixels, self.gaussians.device, where=self._local(key))
        except FormatError:
            self._open.pop(key, None)
            self._compute(camera, key)
            return self.stored(camera).sample(pixels, self.gaussians.device, where=self._local(key))

    def prepare(self, camera: Camera) -> Tensor:
        """Make sure ``camera``'s lists are stored (computing them, holding one view at a time);
        returns its (n,) int64 visible Gaussian ids."""
        key = camera_key(camera)
        if key in self._full:
            return self._full[key].visible
        view = self._opened(camera, key)
        if view is None:
            return self._compute(camera, key).visible
        return torch.from_numpy(np.array(view.visible)).to(self.gaussians.device)

    def __len__(self) -> int:
        """Whole views held in memory."""
        return len(self._full)
