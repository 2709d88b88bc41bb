"""The large SynthRef scene end to end: make, label, train, evaluate, with time and memory per stage.

    .venv/bin/python benchmarks/large_scene_bench.py --workdir /tmp/large [--seed 0] [--stages make,label,train,eval]
                                                     [--scene DIR] [--support-size 320] [--threads 1] [--label-args=--in-process]
                                                     [--train-args=...] [--eval-args='--views 0007,0047']

Each stage is the user's command (``trackref3d synth make --profile large``, ``label`` with the
simulated ``paper-like`` detector, ``train`` with the default ``TrainConfig``, ``eval`` on the
scene's test views), run as a child process with ``OMP_NUM_THREADS=--threads``. A sampler reads
the resident memory of the child and of every process it starts (Ray workers included) once a
second (Linux ``/proc``); the table shows wall seconds, CPU seconds of the process tree (user + system: on a machine
shared with other work, the time the stage would take alone on ``--threads`` cores, up to the
waits it does), the largest single process and the largest sum of the tree. A stage whose output
is already in ``--workdir`` is skipped (delete it to rerun). The evaluation's mIoU per query group
follows the table, and everything is written to ``<workdir>/large_scene_bench.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "trackref3d.cli"]
STAGES = ("make", "label", "train", "eval")


def _processes() -> dict[int, tuple[int, float, int]]:
    """pid -> (parent pid, CPU seconds, resident bytes) of every process, from Linux's ``/proc``."""
    tick, page = os.sysconf("SC_CLK_TCK"), os.sysconf("SC_PAGE_SIZE")
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # the process ended meanwhile
            continue
        # after the command: state, ppid, ..., utime (12th), stime (13th), ..., rss (22nd, pages)
        out[int(entry)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / tick, int(fields[21]) * page)
    return out


def _tree(root: int, table: dict[int, tuple[int, float, int]]) -> list[int]:
    """``root`` and every process below it."""
    children: dict[int, list[int]] = {}
    for pid, (parent, _, _) in table.items():
        children.setdefault(parent, []).append(pid)
    found, stack = [], [root]
    while stack:
        pid = stack.pop()
        if pid in table:
            found.append(pid)
            stack.extend(children.get(pid, []))
    return found


def run_stage(cmd: list[str], threads: int, log: Path) -> dict:
    """Run ``cmd``; returns wall and CPU seconds, peak RSS (GB) of the largest process and of the tree."""
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "PYTHONPATH": str(ROOT),
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
        "HF_HUB_OFFLINE": "1",
        "TRANSFORMERS_OFFLINE": "1",
    }
    start = time.perf_counter()
    with open(log, "w") as out:
        child = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
        peak = {"largest": 0, "sum": 0}
        cpu: dict[int, float] = {}  # pid -> last CPU seconds seen (children that exit keep their last reading)
        done = threading.Event()

        def sample() -> None:
            while not done.is_set():
                table = _processes()
                rss = []
                for pid in _tree(child.pid, table):
                    _, seconds, resident = table[pid]
                    cpu[pid] = seconds
                    rss.append(resident)
                if rss:
                    peak["largest"] = max(peak["largest"], max(rss))
                    peak["sum"] = max(peak["sum"], sum(rss))
                done.wait(1.0)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        code = child.wait()
        done.set()
        sampler.join()
    if code != 0:
        tail = log.read_text()[-3000:]
        raise SystemExit(f"{shlex.join(cmd)} exited with {code}; the end of {log}:\n{tail}")
    return {
        "seconds": time.perf_counter() - start,
        "cpu_seconds": sum(cpu.values()),
        "largest_gb": peak["largest"] / 2**30,
        "sum_gb": peak["sum"] / 2**30,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", required=True, help="where the scene, dataset, field and report go")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scene", help="an existing large scene to use (default: <workdir>/large-s<seed>, made if missing)")
    ap.add_argument("--stages", default=",".join(STAGES))
    ap.add_argument("--support-size", type=int, default=320)
    ap.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS of every stage")
    ap.add_argument("--label-args", default="", help="more options for `trackref3d label`, quoted (--label-args=--in-process)")
    ap.add_argument("--train-args", default="", help="more options for `trackref3d train`, quoted (--train-args='--epochs 2')")
    ap.add_argument(
        "--eval-args", default="", help="more options for `trackref3d eval`, quoted (--eval-args='--views 0007,0047')"
    )
    a = ap.parse_args()
    stages = [s for s in a.stages.split(",") if s]
    unknown = sorted(set(stages) - set(STAGES))
    if unknown:
        raise SystemExit(f"unknown stage(s) {', '.join(unknown)}; choose from {', '.join(STAGES)}")
    work = Path(a.workdir)
    work.mkdir(parents=True, exist_ok=True)
    scene, datasets = Path(a.scene) if a.scene else work / f"large-s{a.seed}", work / "datasets"
    dataset, field, report = datasets / "default" / scene.name, work / "field.pt", work / "eval"
    commands = {
        "make": (scene / "_SUCCESS", [*CLI, "synth", "make", "--profile", "large", "--seed", str(a.seed), "--out", str(scene)]),
        "label": (
            dataset / "_SUCCESS",
            [
                *CLI,
                "label",
                "--scene",
                str(scene),
                "--detector",
                f"simulated:{scene}?profile=paper-like&seed={a.seed}",
                "--segmenter",
                f"simulated:{scene}",
                "--support-size",
                str(a.support_size),
                "--out",
                str(datasets),
                *shlex.split(a.label_args),
            ],
        ),
        "train": (
            field,
            [
                *CLI,
                "train",
                "--dataset",
                str(dataset),
                "--out",
                str(field),
                "--cache",
                str(work / "views"),
                *shlex.split(a.train_args),
            ],
        ),
        "eval": (
            report / "_SUCCESS",
            [*CLI, "eval", "--field", str(field), "--out", str(report), "--overlays", "4", *shlex.split(a.eval_args)],
        ),
    }
    results: dict = {}
    path = work / "large_scene_bench.json"
    if path.exists():
        results = json.loads(path.read_text()).get("stages", {})
    for stage in stages:
        marker, cmd = commands[stage]
        if marker.exists():
            print(f"{stage}: {marker} exists, skipped", flush=True)
            continue
        print(f"{stage}: {shlex.join(cmd)}", flush=True)
        results[stage] = {**run_stage(cmd, a.threads, work / f"{stage}.log"), "command": shlex.join(cmd)}
        path.write_text(json.dumps({"stages": results}, indent=1))
    print(f"\n{'stage':>6} {'wall s':>8} {'cpu s':>8} {'largest GB':>11} {'sum GB':>7}")
    for stage in STAGES:
        if stage in results:
            r = results[stage]
            print(f"{stage:>6} {r['seconds']:>8.0f} {r['cpu_seconds']:>8.0f} {r['largest_gb']:>11.2f} {r['sum_gb']:>7.2f}")
    summary = {}
    if (report / "report.json").exists():
        summary = json.loads((report / "report.json").read_text())["summary"]
        groups = summary.get("groups", {})
        print("\nmIoU on the test views: " + ", ".join(f"{g} {v['miou']:.3f} ({v['pairs']} pairs)" for g, v in groups.items()))
    path.write_text(json.dumps({"stages": results, "eval": summary}, indent=1))


if __name__ == "__main__":
    main()
