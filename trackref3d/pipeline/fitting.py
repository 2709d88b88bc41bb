"""A label job's fit stage: a scene without a 3DGS model is fitted before it is labelled (``--fit``).

:func:`fit_stage` runs where the scene is readable: in-process for ``trackref3d label --in-process``,
as a Ray task of its own for the Ray job (:class:`~trackref3d.pipeline.driver.LabelDriver`, with a GPU
when the job gives its perception workers GPUs). A scene that has a model is labelled as it is.

The fitted scene is published (:func:`trackref3d.fit.fit_scene`) in the job's cache, at
``<out>/<dataset>/_cache/fit/<key>``, the key hashing the scene's content hash, the fit settings
and the versions of the packages that fit: a resubmitted job, or another job over the same scene
with the same settings, labels the model already there instead of fitting again. ``--no-cache``
fits again and replaces it. The rest of the job reads the fitted scene under the capture's own
scene id, and the dataset's manifest records the fit (``backends["fit"]``: :func:`fit_record`).
"""

from __future__ import annotations

import hashlib
import json
from typing import TYPE_CHECKING, Any

from trackref3d import storage
from trackref3d.errors import ConfigError, StorageError

if TYPE_CHECKING:
    from trackref3d.fit.config import FitConfig
    from trackref3d.pipeline.options import LabelJobConfig

#: The stage name of the fitted scenes under the cache root.
FIT_STAGE = "fit"
_FIT_PACKAGES = ("torch", "numpy", "gsplat")
#: The fit report's numbers the dataset's manifest records.
_REPORT_KEYS = ("steps", "gaussians", "psnr", "ssim", "initial_psnr", "eval_on", "working_size", "seconds")


def fit_key(scene_hash: str, config: FitConfig) -> str:
    """The cache key of fitting the scene of ``scene_hash`` with ``config``."""
    from trackref3d.fit.publish import FORMAT, VERSION
    from trackref3d.versions import package_versions

    doc = {
        "scene": scene_hash,
        "config": config.to_dict(),
        "format": [FORMAT, VERSION],
        "versions": package_versions(_FIT_PACKAGES),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:40]


def fit_record(uri: str, fitted_uri: str, report: dict, *, cached: bool) -> dict:
    """What the manifest records of a fit: the capture, the fitted scene, whether the cache held
    it, and the report's key numbers."""
    return {
        "fitted": True,
        "source_uri": storage.normalize(uri),
        "model_uri": storage.normalize(fitted_uri),
        "cached": cached,
        **{k: report.get(k) for k in _REPORT_KEYS},
    }


def fit_outcome(uri: str, fit: dict | None) -> str:
    """One line saying what the fit stage did with the scene at ``uri`` (``fit``: :func:`fit_stage`'s
    ``fit``, None when the scene has its model): the log's line for the Ray job and ``--in-process``."""
    if fit is None:
        return f"{uri} has a 3DGS model: labelled with it (no fit)"
    if fit["cached"]:
        return f"{uri}: reused the fit cached at {fit['model_uri']} ({fit['gaussians']} Gaussians, PSNR {fit['psnr']:.2f} dB)"
    return (
        f"fitted {uri}: {fit['gaussians']} Gaussians in {fit['steps']} steps ({fit['seconds']['total']:.1f} s), "
        f"PSNR {fit['psnr']:.2f} dB; cached at {fit['model_uri']}"
    )


def fit_stage(uri: str, config: LabelJobConfig, cache_root: str) -> dict:
    """Fit the scene at ``uri`` if it has no 3DGS model and ``config.fit`` asks for it.

    Returns ``{"uri", "scene_id", "fit"}``: the scene to label (the fitted one, or ``uri`` itself),
    the capture's scene id (the fitted scene is read under it), and what happened: None when the
    scene has a model, when ``--fit`` is off, or when its dataset is published already and
    ``--overwrite`` is not set (``"published": True``; the job skips it), else :func:`fit_record`
    (``cached``: an earlier fit was reused). ``cache_root`` is the job's ``<out>/<dataset>/_cache``.

    Raises what :func:`~trackref3d.fit.fit_scene` raises (SceneFormatError: no posed images, ...).
    """
    from trackref3d.dataset.store import scene_uri as dataset_scene_uri
    from trackref3d.fit.api import fit_scene
    from trackref3d.fit.publish import read_report
    from trackref3d.scene.scene import detect, load_scene

    uri = storage.normalize(uri)
    if not config.fit or detect(uri).ply is not None:
        return {"uri": uri, "scene_id": None, "fit": None}
    scene = load_scene(uri, load_gaussians=False)
    if not config.overwrite and storage.is_published(dataset_scene_uri(config.out, config.dataset, scene.scene_id)):
        return {"uri": uri, "scene_id": None, "fit": None, "published": True}
    target = storage.join(cache_root, FIT_STAGE, fit_key(scene.content_hash(), config.fitting))
    if config.cache and storage.is_published(target):
        try:
            return {"uri": target, "scene_id": scene.scene_id, "fit": fit_record(uri, target, read_report(target), cached=True)}
        except StorageError:
            pass  # an unreadable report: fit again and replace it
    report = fit_scene(uri, target, config.fitting, overwrite=True)
    return {"uri": target, "scene_id": scene.scene_id, "fit": fit_record(uri, target, report, cached=False)}


def check_model(scene: Any, config: LabelJobConfig) -> None:
    """ConfigError naming ``scene`` when the Gaussian tracker would label it without a model: the
    job then did not ask for a fit (a fitted scene has its model)."""
    if config.tracker == "gaussian" and scene.gaussians is None and scene.gaussians_uri is None:
        raise ConfigError(
            scene.uri,
            "has no 3DGS model, which the gaussian tracker needs: pass --fit to fit one to its posed images "
            "first, or use the flow tracker",
        )
