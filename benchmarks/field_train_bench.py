"""Referring-field training cost on one labelled scene (a benchmark: it prints numbers, asserts nothing).

    .venv/bin/python benchmarks/field_train_bench.py --dataset ROOT/NAME/SCENE [--epochs 3] [--threads 1]

Prints wall and CPU seconds of each phase of ``train_field`` with the default ``TrainConfig``
(loading the scene and the text encoder, the training views' contribution lists, every epoch),
steps and (view, text) pairs per epoch, then the cost of queries: contribution lists of the
scene's test views and all of their objects' texts through a ``FieldPredictor``. The target
budget for a 6-object, 48-view 160x120 SynthRef scene is 5 minutes for training plus evaluation
on the 2-core CPU (training aimed at 3 minutes or less).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import torch


class Clock:
    def __init__(self) -> None:
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def lap(self) -> dict:
        wall, cpu = time.perf_counter(), time.process_time()
        out = {"wall_s": round(wall - self.wall, 2), "cpu_s": round(cpu - self.cpu, 2)}
        self.wall, self.cpu = wall, cpu
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True, help="a published consensus dataset scene")
    ap.add_argument("--epochs", type=int, default=None, help="default: TrainConfig's")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: what the tests use)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from trackref3d.dataset import read_dataset
    from trackref3d.field import FieldPredictor, TrainConfig, Trainer
    from trackref3d.scene import load_scene

    clock = Clock()
    ds = read_dataset(args.dataset)
    if ds.scene_uri is None:
        ap.error(f"{args.dataset}: the dataset does not say where its scene is")
    scene = load_scene(ds.scene_uri)
    config = TrainConfig() if args.epochs is None else TrainConfig(epochs=args.epochs)
    trainer = Trainer(ds, scene, config, device=args.device)
    report: dict[str, Any] = {"config": config.to_dict(), "load": clock.lap()}
    trainer.prepare()
    report["contributions"] = {**clock.lap(), "views": len(trainer.view_ids)}
    report["per_epoch"] = {"steps": trainer.steps_per_epoch, "pairs": trainer.data.num_pairs}
    report["epochs"] = []
    for _ in range(config.epochs):
        trainer.run(trainer.steps_per_epoch)
        report["epochs"].append(clock.lap())
    report["train_total_s"] = round(
        sum(v["wall_s"] for k, v in report.items() if k in ("load", "contributions"))
        + sum(e["wall_s"] for e in report["epochs"]),
        1,
    )
    test = [v for v in scene.views if str(v.metadata.get("synthref_split", "")) == "test"] or scene.views[-6:]
    predictor = FieldPredictor(
        trainer.model.eval(), trainer.encoder, scene, state={"config": config.to_dict()}, device=trainer.device
    )
    for v in test:
        predictor.views.get(v.camera)
    report["test_contributions"] = {**clock.lap(), "views": len(test)}
    texts = sorted({t for tr in ds.tracks for t in (tr.canonical_label, *tr.descriptions)})
    for v in test:
        predictor.predict(v.camera, texts)
    report["queries"] = {**clock.lap(), "texts": len(texts), "views": len(test)}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
