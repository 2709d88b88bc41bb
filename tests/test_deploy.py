"""deploy/: the image recipe, the KubeRay manifests and the cluster-launcher YAML, parsed and cross-checked.

Pure parsing: no Ray cluster, no Docker, no network. What it holds deploy/ to:
- every YAML file parses, and every Kubernetes document has an apiVersion, a kind and a name;
- deploy/images.json is the one list of images: each names an existing Dockerfile whose ARGs take
  its build arguments, and every image a manifest or the launcher runs is one of its tags;
- every Ray cluster (the RayCluster, each RayJob's own cluster) has a head group and the
  ``cpu-workers`` and ``gpu-workers`` groups, the GPU group asking Kubernetes for ``nvidia.com/gpu``
  and Ray for as many ``num-gpus``;
- AWS credentials reach every container through a ``secretKeyRef`` into the example Secret, never as a
  literal value;
- every ``python /app/jobs/X.py ...`` in a RayJob entrypoint, a container command, a launcher command
  or a code block of deploy/README.md runs an existing ``jobs/X.py`` with options that the matching
  ``trackref3d`` command (label-bulk, train-bulk) accepts, found by introspecting the typer app.
"""

from __future__ import annotations

import json
import re
import shlex
import tomllib
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
IMAGES_JSON = DEPLOY / "images.json"
LAUNCHER = DEPLOY / "cluster-launcher.yaml"
SECRET_EXAMPLE = DEPLOY / "kuberay" / "secret.example.yaml"
README = DEPLOY / "README.md"
#: Where the Dockerfile copies the repository: /app/jobs/X.py is the repository's jobs/X.py.
APP_DIR = "/app/"

#: Each job entrypoint takes the options of one ``trackref3d`` command.
JOB_COMMANDS = {"label_scenes.py": "label-bulk", "train_fields.py": "train-bulk"}
#: Options whose value is a backend spec NAME[:PATH][?...]; a PATH on local disk must be mounted in the pods.
SPEC_OPTIONS = ("--detector", "--segmenter", "--captioner", "--text-encoder")
#: Variables that every Ray container and submitter must take from the Secret.
REQUIRED_SECRET_ENV = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY")
#: Variables that may only ever come from a Secret.
CREDENTIAL_ENV = (*REQUIRED_SECRET_ENV, "AWS_SESSION_TOKEN")
#: An AWS access key id; only the example Secret may show one.
ACCESS_KEY_RE = re.compile(r"\b(?:AKIA|ASIA)[0-9A-Z]{16}\b")


# --------------------------------------------------------------------------- reading deploy/


def yaml_files() -> list[Path]:
    return sorted([*DEPLOY.rglob("*.yaml"), *DEPLOY.rglob("*.yml")])


@cache
def documents() -> list[tuple[str, dict]]:
    """Every YAML document under deploy/ as ``(file:index, document)``; a file that does not parse raises."""
    out = []
    for path in yaml_files():
        for i, doc in enumerate(yaml.safe_load_all(path.read_text())):
            if doc is not None:
                out.append((f"{path.relative_to(ROOT)}:{i}", doc))
    return out


def k8s_documents(kind: str | None = None) -> list[tuple[str, dict]]:
    return [(where, d) for where, d in documents() if "apiVersion" in d and (kind is None or d.get("kind") == kind)]


def launcher() -> dict:
    return yaml.safe_load(LAUNCHER.read_text())


@cache
def images() -> dict:
    return json.loads(IMAGES_JSON.read_text())


def image_variants() -> dict[str, str]:
    """tag -> variant (``cpu`` / ``gpu``) of every image deploy/images.json lists."""
    return {image["tag"]: image["variant"] for image in images()["images"]}


def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def pinned(name: str) -> str:
    """The version pyproject.toml pins ``name`` (extras ignored) to."""
    for req in pyproject()["project"]["dependencies"]:
        m = re.fullmatch(rf"{re.escape(name)}(\[[^\]]*\])?==(\S+)", req)
        if m:
            return m.group(2)
    raise AssertionError(f"pyproject.toml pins no {name}")


def containers(obj, where: str) -> Iterator[tuple[str, dict]]:
    """Every container (and init container) of every pod template inside ``obj``."""
    if isinstance(obj, dict):
        for key in ("containers", "initContainers"):
            if isinstance(obj.get(key), list):
                for c in obj[key]:
                    yield f"{where} {key}[{c.get('name')}]", c
        for key, value in obj.items():
            yield from containers(value, f"{where}.{key}")
    elif isinstance(obj, list):
        for i, value in enumerate(obj):
            yield from containers(value, f"{where}[{i}]")


def cluster_specs() -> list[tuple[str, dict]]:
    """The RayCluster specs: each RayCluster's and each RayJob's own ``rayClusterSpec``."""
    out = [(f"{w} RayCluster {d['metadata']['name']}", d["spec"]) for w, d in k8s_documents("RayCluster")]
    for w, d in k8s_documents("RayJob"):
        if "rayClusterSpec" in d["spec"]:
            out.append((f"{w} RayJob {d['metadata']['name']}", d["spec"]["rayClusterSpec"]))
    return out


def worker_groups(spec: dict) -> dict[str, dict]:
    return {g["groupName"]: g for g in spec.get("workerGroupSpecs", [])}


def group_containers(group: dict) -> list[dict]:
    return group["template"]["spec"]["containers"]


def readme_commands() -> list[str]:
    """The shell commands of deploy/README.md's code blocks, ``\\``-continued lines joined."""
    commands = []
    for block in re.findall(r"^```[^\n]*\n(.*?)^```", README.read_text(), flags=re.M | re.S):
        for command in re.sub(r"\\\n\s*", " ", block).splitlines():
            if command.strip():
                commands.append(command)
    return commands


def command_texts() -> list[tuple[str, str]]:
    """``(where, shell text)`` of everything deploy/ runs: RayJob entrypoints, container commands and
    args, the launcher's command lists, the README's commands."""
    out = []
    for where, doc in k8s_documents("RayJob"):
        out.append((f"{where} RayJob {doc['metadata']['name']} entrypoint", doc["spec"].get("entrypoint", "")))
    for where, doc in k8s_documents():
        for cwhere, c in containers(doc, where):
            words = [*c.get("command", []), *c.get("args", [])]
            if words:
                out.append((f"{cwhere} command", " ".join(words)))
    for key, value in launcher().items():
        if key.endswith("_commands"):
            out += [(f"{LAUNCHER.relative_to(ROOT)} {key}", line) for line in value]
    out += [(str(README.relative_to(ROOT)), line) for line in readme_commands() if "jobs/" in line]
    return out


JOB_RE = re.compile(r"^(?P<prefix>.*?)jobs/(?P<script>[A-Za-z0-9_]+\.py)$")
COMMAND_END = {"&&", "||", ";", "|", "&"}


def job_invocations() -> list[tuple[str, str, str, list[str]]]:
    """Every run of a jobs/ script: ``(where, path as written, script name, its arguments)``."""
    out = []
    for where, text in command_texts():
        try:
            words = shlex.split(text, comments=True)
        except ValueError as exc:
            raise AssertionError(f"{where}: not a shell command ({exc}): {text!r}") from None
        for i, word in enumerate(words):
            m = JOB_RE.match(word)
            if m is None:
                continue
            args = []
            for arg in words[i + 1 :]:
                if arg in COMMAND_END:
                    break
                args.append(arg)
            out.append((where, word, m.group("script"), args))
    return out


def option_names(args: list[str]) -> list[str]:
    return [a.split("=", 1)[0] for a in args if a.startswith("--")]


def cli_command(name: str):
    """The click command behind ``trackref3d NAME`` (a clear failure when it does not exist yet)."""
    import typer.core
    import typer.main

    from trackref3d.cli import app

    group = typer.main.get_command(app)
    assert isinstance(group, typer.core.TyperGroup), "the trackref3d app has subcommands"
    commands = group.commands
    assert name in commands, (
        f"`trackref3d {name}` does not exist (trackref3d.cli has: {', '.join(sorted(commands))}); "
        f"deploy/ runs {', '.join(s for s, c in JOB_COMMANDS.items() if c == name)} with its options"
    )
    return commands[name]


# --------------------------------------------------------------------------- the files themselves


def test_every_yaml_file_parses():
    assert yaml_files(), "no YAML under deploy/"
    for path in yaml_files():
        try:
            docs = [d for d in yaml.safe_load_all(path.read_text()) if d is not None]
        except yaml.YAMLError as exc:
            pytest.fail(f"{path.relative_to(ROOT)} does not parse: {exc}")
        assert docs, f"{path.relative_to(ROOT)} holds no document"
        for doc in docs:
            assert isinstance(doc, dict), f"{path.relative_to(ROOT)}: a document is a {type(doc).__name__}, not a mapping"
    for where, doc in k8s_documents():
        assert doc.get("kind") and doc.get("metadata", {}).get("name"), (
            f"{where}: a Kubernetes object needs kind and metadata.name"
        )
    kinds = {d["kind"] for _, d in k8s_documents()}
    assert {"RayCluster", "RayJob", "Secret"} <= kinds, f"deploy/ defines {sorted(kinds)}"
    assert {"label_scenes.py", "train_fields.py"} <= {s for w, _, s, _ in job_invocations() if "RayJob" in w}, (
        "a RayJob runs each of jobs/label_scenes.py and jobs/train_fields.py"
    )


def test_images_json_names_dockerfiles_and_their_build_args():
    listed = images()["images"]
    tags = [image["tag"] for image in listed]
    assert len(tags) == len(set(tags)), f"a tag is listed twice: {tags}"
    assert {image["variant"] for image in listed} == {"cpu", "gpu"}
    version = pyproject()["project"]["version"]
    assert (ROOT / images().get("context", ".")).is_dir()
    for image in listed:
        repo, _, tag = image["tag"].rpartition(":")
        assert repo and tag.startswith(version), f"{image['tag']}: the tag should start with the project's version {version}"
        dockerfile = ROOT / image["dockerfile"]
        assert dockerfile.is_file(), f"{image['tag']}: {image['dockerfile']} does not exist"
        text = dockerfile.read_text()
        declared = set(re.findall(r"^\s*ARG\s+([A-Za-z_][A-Za-z0-9_]*)", text, flags=re.M))
        for key in image.get("build_args", {}):
            assert key in declared, f"{image['tag']}: {image['dockerfile']} declares no ARG {key}"
        assert image.get("build_args", {}).get("VARIANT") == image["variant"], f"{image['tag']}: VARIANT must be its variant"
        assert image["build_args"].get("RAY_VERSION", pinned("ray")) == pinned("ray")
        # Whatever the Dockerfile runs from deploy/ exists.
        for script in re.findall(r"\b(deploy/[\w./-]+\.py)\b", text):
            assert (ROOT / script).is_file(), f"{image['dockerfile']} runs {script}, which does not exist"


def test_dockerfile_is_the_project_on_ray():
    text = (DEPLOY / "Dockerfile").read_text()
    m = re.search(r"^ARG RAY_VERSION=(\S+)", text, flags=re.M)
    assert m and m.group(1) == pinned("ray"), "ARG RAY_VERSION must default to pyproject.toml's ray pin"
    assert re.search(r"^FROM rayproject/ray:\$\{RAY_VERSION\}-py311\b", text, flags=re.M), "the CPU base is Ray's py311 image"
    assert re.search(r"^WORKDIR /app$", text, flags=re.M)
    for name in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"):
        assert re.search(rf"\b{name}=1\b", text), f"the image must set {name}=1 (weights are never downloaded)"
    assert "https://download.pytorch.org/whl/cpu" in text, "the CPU image takes torch from the CPU wheel index"
    assert re.search(r"pip install [^\n]*\"\.\$\{extras\}\"", text), "the project is installed with pip install .[extras]"
    ignored = (ROOT / ".dockerignore").read_text().split()
    for path in (".venv", "build", "demo-out"):
        assert path in ignored, f".dockerignore should keep {path} out of the build context"


def test_build_commands_follow_images_json():
    import importlib.util

    spec = importlib.util.spec_from_file_location("build_images", DEPLOY / "build_images.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    commands = module.build_commands(images(), push=True)
    builds = [c for c in commands if c[:2] == ["docker", "build"]]
    assert [c[c.index("-t") + 1] for c in builds] == list(image_variants())
    assert [c[2] for c in commands if c[:2] == ["docker", "push"]] == list(image_variants())
    gpu = module.build_commands(images(), variant="gpu")
    assert len(gpu) == 1 and "VARIANT=gpu" in gpu[0]


# --------------------------------------------------------------------------- images


def manifest_images() -> list[tuple[str, str | None]]:
    """``(where, image)`` of every container and launcher node type (None: a container names no image)."""
    out = [(cwhere, c.get("image")) for where, doc in k8s_documents() for cwhere, c in containers(doc, where)]
    cfg = launcher()
    for key in ("image", "head_image", "worker_image"):
        if key in cfg.get("docker", {}):
            out.append((f"{LAUNCHER.relative_to(ROOT)} docker.{key}", cfg["docker"][key]))
    for name, node_type in cfg.get("available_node_types", {}).items():
        for key in ("image", "head_image", "worker_image"):
            if key in node_type.get("docker", {}):
                out.append((f"{LAUNCHER.relative_to(ROOT)} {name}.docker.{key}", node_type["docker"][key]))
    return out


def test_every_image_is_built_by_images_json():
    known = image_variants()
    used = manifest_images()
    assert used, "no container image found in deploy/"
    for where, image in used:
        assert image in known, f"{where}: image {image!r} is not one of deploy/images.json's tags {sorted(known)}"
    assert {image for _, image in used} == set(known), "every image deploy/images.json builds is used somewhere"


def test_gpu_groups_run_the_gpu_image_and_the_rest_the_cpu_image():
    variants = image_variants()
    for where, spec in cluster_specs():
        for c in spec["headGroupSpec"]["template"]["spec"]["containers"]:
            assert variants.get(c["image"]) == "cpu", f"{where}: the head runs {c['image']}, not the CPU image"
        for name, group in worker_groups(spec).items():
            want = "gpu" if "gpu" in name else "cpu"
            for c in group_containers(group):
                assert variants.get(c["image"]) == want, f"{where} {name}: runs {c['image']}, not the {want.upper()} image"
    cfg = launcher()
    for name, node_type in cfg["available_node_types"].items():
        image = node_type.get("docker", {}).get("worker_image", cfg["docker"]["image"])
        want = "gpu" if "gpu" in name else "cpu"
        assert variants.get(image) == want, f"{LAUNCHER.name} {name}: runs {image}, not the {want.upper()} image"


# --------------------------------------------------------------------------- Ray clusters


def test_ray_clusters_have_a_head_and_cpu_and_gpu_worker_groups():
    specs = cluster_specs()
    assert any("RayCluster" in w for w, _ in specs), "deploy/kuberay has no RayCluster"
    for where, spec in specs:
        assert spec.get("rayVersion") == pinned("ray"), f"{where}: rayVersion {spec.get('rayVersion')!r}"
        head = spec.get("headGroupSpec")
        assert head and head["template"]["spec"]["containers"], f"{where}: no head group"
        groups = worker_groups(spec)
        assert {"cpu-workers", "gpu-workers"} <= set(groups), f"{where}: worker groups {sorted(groups)}"
        for params in [head.get("rayStartParams", {})] + [g.get("rayStartParams", {}) for g in groups.values()]:
            for key, value in params.items():
                assert isinstance(value, str), f"{where}: rayStartParams {key}: {value!r} must be a string (KubeRay's schema)"
        for name, group in groups.items():
            lo, n, hi = group.get("minReplicas", 0), group.get("replicas", 0), group.get("maxReplicas", 0)
            assert 0 <= lo <= n <= hi and hi >= 1, f"{where} {name}: replicas {n} outside [{lo}, {hi}]"
            for c in group_containers(group):
                limits = c.get("resources", {}).get("limits", {})
                assert "cpu" in limits and "memory" in limits, f"{where} {name}: {c['name']} has no CPU / memory limits"
        gpu = groups["gpu-workers"]
        gpus = [int(str(c["resources"]["limits"].get("nvidia.com/gpu", 0))) for c in group_containers(gpu)]
        assert sum(gpus) >= 1, f"{where} gpu-workers: no container asks for nvidia.com/gpu"
        for c in group_containers(gpu):
            requests = c["resources"].get("requests", {})
            if "nvidia.com/gpu" in requests:
                assert str(requests["nvidia.com/gpu"]) == str(c["resources"]["limits"]["nvidia.com/gpu"])
        assert gpu.get("rayStartParams", {}).get("num-gpus") == str(sum(gpus)), (
            f"{where} gpu-workers: rayStartParams num-gpus must be the pod's nvidia.com/gpu ({sum(gpus)})"
        )
        for c in group_containers(groups["cpu-workers"]):
            assert "nvidia.com/gpu" not in c.get("resources", {}).get("limits", {}), f"{where} cpu-workers asks for a GPU"


def test_rayjobs_own_their_cluster_or_select_one():
    jobs = k8s_documents("RayJob")
    assert jobs
    for where, doc in jobs:
        spec = doc["spec"]
        assert spec.get("entrypoint", "").strip(), f"{where}: no entrypoint"
        assert ("rayClusterSpec" in spec) != ("clusterSelector" in spec), f"{where}: needs rayClusterSpec or clusterSelector"
        if spec.get("shutdownAfterJobFinishes"):
            assert "rayClusterSpec" in spec, f"{where}: KubeRay shuts down only a cluster the RayJob created"
        template = spec.get("submitterPodTemplate")
        if template:
            assert template["spec"].get("restartPolicy") == "Never", f"{where}: the submitter pod must not restart"


def test_model_weights_named_by_the_jobs_are_mounted():
    for where, doc in k8s_documents("RayJob"):
        spec = doc["spec"]
        if "rayClusterSpec" not in spec:
            continue
        words = shlex.split(spec["entrypoint"])
        paths = []
        for option, value in zip(words, words[1:]):
            if option in SPEC_OPTIONS and ":" in value:
                path = value.split(":", 1)[1].split("?", 1)[0]
                if path.startswith("/"):
                    paths.append(path)
        cluster = spec["rayClusterSpec"]
        pods = [cluster["headGroupSpec"]] + list(worker_groups(cluster).values())
        for pod in pods:
            for c in pod["template"]["spec"]["containers"]:
                mounts = [m["mountPath"].rstrip("/") + "/" for m in c.get("volumeMounts", [])]
                for path in paths:
                    assert any(path.startswith(m) for m in mounts), f"{where}: {path} is not mounted in {c['name']}"


# --------------------------------------------------------------------------- credentials


def test_aws_credentials_come_from_a_secret_key_ref():
    secret = [d for _, d in documents() if d.get("kind") == "Secret" and d["metadata"]["name"]]
    assert secret, f"{SECRET_EXAMPLE.relative_to(ROOT)} defines no Secret"
    keys = {d["metadata"]["name"]: set(d.get("stringData", {})) | set(d.get("data", {})) for d in secret}
    checked = 0
    for where, doc in k8s_documents():
        if doc["kind"] == "Secret":
            continue
        for cwhere, c in containers(doc, where):
            env = {e["name"]: e for e in c.get("env", [])}
            for name, entry in env.items():
                ref = entry.get("valueFrom", {}).get("secretKeyRef")
                if name in CREDENTIAL_ENV:
                    assert "value" not in entry and ref, f"{cwhere}: {name} must come from a secretKeyRef, never a literal value"
                if ref:
                    assert ref["key"] in keys.get(ref["name"], set()), (
                        f"{cwhere}: {name} reads key {ref['key']!r} of Secret {ref['name']!r}, which "
                        f"{SECRET_EXAMPLE.relative_to(ROOT)} does not define"
                    )
            if doc["kind"] in ("RayCluster", "RayJob"):
                for name in REQUIRED_SECRET_ENV:
                    assert name in env, f"{cwhere}: no {name} (every Ray container and submitter reads the Secret)"
                checked += 1
            assert not c.get("envFrom"), f"{cwhere}: envFrom would hide which variables come from where; use secretKeyRef"
    assert checked, "no Ray container found"
    for path in sorted(DEPLOY.rglob("*")):
        if path.is_file() and path != SECRET_EXAMPLE and path.suffix in (".yaml", ".yml", ".md", ".json", ".py", ""):
            text = path.read_text()
            assert not ACCESS_KEY_RE.search(text), f"{path.relative_to(ROOT)} holds what looks like an AWS access key id"
            for name in CREDENTIAL_ENV:
                assert not re.search(rf"{name}=(?!\$|\")[^\s\"']+", text), f"{path.relative_to(ROOT)} sets {name} to a literal"


# --------------------------------------------------------------------------- the cluster launcher


def test_cluster_launcher_has_head_cpu_and_gpu_node_types():
    import os

    import jsonschema
    import ray.autoscaler

    cfg = launcher()
    schema = json.loads(Path(os.path.dirname(ray.autoscaler.__file__), "ray-schema.json").read_text())
    jsonschema.validate(cfg, schema)  # the schema `ray up` checks against
    types = cfg["available_node_types"]
    assert cfg["head_node_type"] in types
    workers = [n for n in types if n != cfg["head_node_type"]]
    assert any("cpu" in n for n in workers) and any("gpu" in n for n in workers), f"node types {sorted(types)}"
    assert cfg["docker"]["image"] in image_variants()
    assert cfg.get("setup_commands") == [], "the image holds the project: nothing to install on the nodes"


# --------------------------------------------------------------------------- job entrypoints


def test_job_entrypoints_are_scripts_of_the_repository():
    invocations = job_invocations()
    assert {s for _, _, s, _ in invocations} >= set(JOB_COMMANDS), f"found runs of {sorted({s for _, _, s, _ in invocations})}"
    missing = []
    for where, written, script, _ in invocations:
        prefix = written[: -len(f"jobs/{script}")]
        assert prefix in ("", APP_DIR), f"{where}: {written} is not under {APP_DIR} (where the image holds the repository)"
        assert script in JOB_COMMANDS, f"{where}: runs jobs/{script}, which matches no trackref3d command {sorted(JOB_COMMANDS)}"
        if not (ROOT / "jobs" / script).is_file():
            missing.append(f"{where}: runs {written}, but jobs/{script} does not exist in the repository")
    assert not missing, "\n".join(sorted(set(missing)))


def test_job_entrypoint_options_are_options_of_their_cli_command():
    problems = []
    for where, _, script, args in job_invocations():
        command = cli_command(JOB_COMMANDS[script])
        known = {opt for p in command.params for opt in (*p.opts, *getattr(p, "secondary_opts", []))}
        unknown = [o for o in option_names(args) if o not in known]
        if unknown:
            problems.append(f"{where}: jobs/{script} is given {unknown}, not options of `trackref3d {command.name}`")
            continue
        try:  # the values too: types, ranges and required options, as the job would parse them
            command.make_context(command.name, list(args))
        except Exception as exc:  # click's UsageError / BadParameter
            problems.append(f"{where}: `trackref3d {command.name}` refuses {shlex.join(args)}: {exc}")
    assert not problems, "\n".join(problems)


def test_the_job_service_runs_serve_against_the_clusters_jobs_api():
    deployments = [(w, d) for w, d in k8s_documents("Deployment") if d["metadata"]["name"] == "trackref3d-service"]
    assert deployments, "deploy/ has no Deployment of the job service"
    where, doc = deployments[0]
    (cwhere, c), *_ = list(containers(doc, where))
    assert c["command"][:2] == ["trackref3d", "serve"], f"{cwhere}: {c['command']}"
    command = cli_command("serve")
    ctx = command.make_context("serve", list(c["command"][2:]))  # parses as `trackref3d serve` would
    head = [d for _, d in k8s_documents("RayCluster")][0]["metadata"]["name"]
    assert ctx.params["ray_address"] == f"http://{head}-head-svc:8265"
    assert c["readinessProbe"]["httpGet"]["path"] == "/v1/health"
    mounts = {m["mountPath"] for m in c["volumeMounts"]}
    home = {e["name"]: e.get("value") for e in c["env"]}["TRACKREF3D_HOME"]
    assert home in mounts, f"{cwhere}: the records (TRACKREF3D_HOME={home}) are not on a volume"
    assert 'extras="[service]"' in (ROOT / "deploy" / "Dockerfile").read_text(), "the image lacks the [service] extra"
