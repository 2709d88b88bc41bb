"""``trackref3d fit``: a 3DGS model fitted to a capture's posed images, published as a scene.

The fitting options are :class:`~trackref3d.fit.config.FitConfig`'s, derived from its declaration
(:mod:`trackref3d.cli._options`): none is written here.
"""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer
from rich.markup import escape

from trackref3d.cli._options import keyword, options_command
from trackref3d.cli._ui import err, step_progress

#: Seconds between two progress lines when stderr is not a terminal.
LOG_EVERY_S = 30.0


def fit_progress():
    """``report(stage, done, total, record)`` of a fit: the images read, then the steps with their loss
    and Gaussians (:func:`~trackref3d.cli._ui.step_progress`)."""
    return step_progress(
        lambda rec: f"loss {rec['loss']:.4f}, {rec['gaussians']} Gaussians",
        logged="fit",
        labels={"images": "reading images"},
        default_label="fitting",
        every_s=LOG_EVERY_S,
    )


def _fit(values: dict[str, Any], *, scene: str, out_uri: str, overwrite: bool, as_json: bool) -> None:
    from trackref3d.fit import FitConfig, fit_scene
    from trackref3d.options import from_dict

    config = from_dict(FitConfig, values)
    with fit_progress() as report:
        result = fit_scene(scene, out_uri, config, overwrite=overwrite, progress=report)
    if as_json:
        print(json.dumps({k: v for k, v in result.items() if k not in ("per_view", "history")}, indent=2))
    err.print(
        f"fitted {result['gaussians']} Gaussians in {result['steps']} steps ({result['seconds']['fit']:.1f} s) "
        f"at {result['working_size'][0]}x{result['working_size'][1]}: PSNR {result['psnr']:.2f} dB, "
        f"SSIM {result['ssim']:.3f} on {len(result['eval_views'])} {result['eval_on'].replace('_', '-')} view(s) "
        f"({result['metric_region']}; initial model {result['initial_psnr']:.2f} dB); published {escape(result['uri'])}",
        highlight=False,
    )


def _fit_command():
    """``trackref3d fit``: where to read and write, then every option of :class:`FitConfig`."""
    from trackref3d.fit.config import FitConfig

    extra = [
        keyword(
            "scene",
            Annotated[
                str,
                typer.Option(
                    "--scene", help="Capture with posed images: transforms.json, COLMAP, LLFF (local path, file:// or s3://)."
                ),
            ],
        ),
        keyword(
            "out_uri",
            Annotated[str, typer.Option("--out", help="Folder to publish the fitted scene in (a new one, local or s3://).")],
        ),
        keyword(
            "overwrite",
            Annotated[bool, typer.Option("--overwrite", help="Replace a fit published at --out once the new one is ready.")],
            False,
        ),
        keyword("as_json", Annotated[bool, typer.Option("--json", help="Print the fit report as JSON on stdout.")], False),
    ]
    return options_command(
        FitConfig,
        _fit,
        name="fit",
        extra=extra,
        doc="Fit a 3DGS model to a capture's posed images (CPU) and publish the scene with it at --out.\n\n"
        "--out receives the capture's cameras, images and masks, the model as gaussians.ply and the fit "
        "report (fit.json: steps, Gaussians, PSNR / SSIM on the held-out views, time, peak memory); "
        "every other command reads it as a scene.",
    )


def register(app: typer.Typer) -> None:
    app.command("fit")(_fit_command())
