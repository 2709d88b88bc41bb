"""One source of truth for options: the records of trackref3d.pipeline.options and the training
settings (TrainConfig) they embed, and the command line, the service's request models and the Ray
job's argv derived from them."""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path

import pytest
import typer
from typer.core import TyperGroup
from typer.main import get_command

from services import models
from trackref3d.cli import app
from trackref3d.cli._options import option_values
from trackref3d.errors import ConfigError
from trackref3d.field.config import TrainConfig
from trackref3d.options import as_dict, embed, from_dict, option, option_fields, to_argv
from trackref3d.pipeline.options import LabelJobConfig, TrainJobConfig

JOBS = [("label-bulk", LabelJobConfig, models.LabelOptions), ("train-bulk", TrainJobConfig, models.TrainOptions)]


def _cli_params(command: str) -> dict:
    group = get_command(app)
    assert isinstance(group, TyperGroup), "the trackref3d app has subcommands"
    return {p.name: p for p in group.commands[command].params}


def _cli_default(f, param):
    if f.info.many and param.default is not None:
        return tuple(param.default.split(","))
    return param.default


@pytest.mark.parametrize(("command", "record", "model"), JOBS, ids=[j[0] for j in JOBS])
def test_every_option_is_on_the_command_line_and_in_the_service_with_the_same_default(command, record, model):
    params = _cli_params(command)
    service = model.model_fields
    for f in option_fields(record):
        assert f.name in params, f"{command} lacks --{f.name}"
        param = params[f.name]
        assert f.flag in param.opts, (f.name, param.opts)
        assert f.name in service, f"the service's {model.__name__} lacks {f.name}"
        if f.required:
            assert param.required and service[f.name].is_required(), f.name
            continue
        assert _cli_default(f, param) == f.default, (f.name, param.default, f.default)
        default = service[f.name].default
        assert (tuple(default) if f.info.many and default is not None else default) == f.default, (f.name, default)
        assert param.help == f.info.help or param.help.startswith(f.info.help), f.name
    # and nothing else: the service accepts no option the record does not have
    assert set(service) == {f.name for f in option_fields(record)}


def _away(f):
    """A value of option ``f`` other than its default, within its bounds (None where 0 lifts a bound
    that is set by default)."""
    info = f.info
    if f.base is bool:
        return not f.default
    if f.info.many:
        return ("s0", "s1")
    if f.base is int:
        if info.unbounded is not None and f.default is not None:
            return None
        return int(info.minimum or 0) + 2 if f.default in (None, 0, 1, 2, 3) else int(f.default) + 1
    if f.base is float:  # halfway to the lower bound, else to the upper one (``ratio_floor`` stays below ``ratio_start``)
        low = max((b for b in (info.minimum, info.greater_than) if b is not None), default=None)
        top = min((b for b in (info.maximum, info.less_than) if b is not None), default=None)
        if low is not None and f.default > low:
            return (f.default + low) / 2
        return f.default + 0.5 if top is None else (f.default + top) / 2
    return None


def _non_defaults(record):
    """A record with every option away from its default (within its bounds)."""
    values = {}
    for f in option_fields(record):
        if f.base in (bool, int, float) or f.info.many:
            values[f.name] = _away(f)
        elif f.info.allowed() is not None:
            values[f.name] = [c for c in f.info.allowed() if c != f.default][0]
        elif f.name == "device":
            values[f.name] = "cuda:1"
        elif f.name == "max_failed_views":
            values[f.name] = "3"
        elif f.info.kind == "uri":
            values[f.name] = "s3://bucket/out dir"
        elif f.info.kind == "spec":
            values[f.name] = f"simulated?seed=2&name={f.name}"
        else:
            values[f.name] = "other-name"
    return from_dict(record, values)


@pytest.mark.parametrize(("command", "record", "model"), JOBS, ids=[j[0] for j in JOBS])
def test_the_argv_of_a_record_parses_back_into_an_equal_record(command, record, model):
    for original in (
        _non_defaults(record),
        from_dict(record, {f.name: "/x" if f.info.kind == "uri" else "minilm" for f in option_fields(record) if f.required}),
    ):
        argv = to_argv(original)
        required = {"label-bulk": ["--scenes", "/s"], "train-bulk": ["--datasets", "/d"]}[command]
        cmd = get_command(app).commands[command]
        ctx = cmd.make_context(command, required + argv)
        fields = option_fields(record)
        parsed = from_dict(record, option_values(fields, {f.name: ctx.params[f.name] for f in fields}))
        assert parsed == original, argv
        # the service's JSON of the record is the record again
        body = model(**as_dict(original)).model_dump(mode="json")
        assert from_dict(record, body) == original


@pytest.mark.parametrize(
    ("record", "options", "flag"),
    [
        (LabelJobConfig, {"workers": 0}, "--workers"),
        (LabelJobConfig, {"batch_size": 1000}, "--batch-size"),
        (LabelJobConfig, {"tracker": "nope"}, "--tracker"),
        (LabelJobConfig, {"device": "tpu"}, "--device"),
        # the embedded fit settings are refused under the flags the label commands offer them as
        (LabelJobConfig, {"fit_steps": 0}, "--fit-steps"),
        (LabelJobConfig, {"fit_masks": "alpha"}, "--fit-masks"),
        (LabelJobConfig, {"fit_refine_start": 10, "fit_refine_stop": 5}, "--fit-refine-stop"),
        (TrainJobConfig, {"objective": "mse"}, "--objective"),
        (TrainJobConfig, {"epochs": 0}, "--epochs"),
        (TrainJobConfig, {"gpus_per_task": -1}, "--gpus-per-task"),
        (TrainJobConfig, {"mlp_lr": 0.0}, "--mlp-lr"),
        (TrainJobConfig, {"word_dropout": 1.0}, "--word-dropout"),
        (TrainJobConfig, {"max_steps": -1}, "--max-steps"),
        (TrainJobConfig, {"pixels_per_step": 2.5}, "--pixels"),
        (TrainJobConfig, {"aliases": "no"}, "--aliases"),
        (TrainJobConfig, {"ratio_floor": 0.5}, "--ratio-floor"),
    ],
)
def test_records_refuse_values_their_options_do_not_take(record, options, flag):
    required = {"out": "/tmp/out", "detector": "simulated"} if record is LabelJobConfig else {}
    with pytest.raises(ConfigError) as exc:
        from_dict(record, {**required, **options})
    assert exc.value.where == flag


def test_the_fit_settings_of_label_are_the_fit_commands_own_under_a_prefix():
    from trackref3d.fit import FitConfig

    params = _cli_params("label")
    fit = option_fields(FitConfig)
    embedded = [f for f in option_fields(LabelJobConfig) if f.path == ("fitting",)]
    assert [f.name for f in embedded] == ["fit_" + f.name for f in fit]
    assert [f.default for f in embedded] == [f.default for f in fit]  # declared once: the defaults are the record's
    for f in embedded:
        assert f.name in params and f.flag in params[f.name].opts, f.name
    job = from_dict(LabelJobConfig, {"out": "/o", "detector": "simulated", "fit": True, "fit_steps": 7, "fit_max_gaussians": 0})
    assert job.fitting == FitConfig(steps=7, max_gaussians=None)
    assert as_dict(job)["fit_steps"] == 7 and "steps" not in as_dict(job)


def test_the_service_refuses_what_the_record_refuses():
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        models.LabelOptions(out="/o", detector="simulated", tracker="nope")
    with pytest.raises(ValidationError):
        models.LabelOptions(out="/o", detector="simulated", max_failed_views="10 %")
    assert models.LabelOptions(out="/o", detector="simulated", tracker="oracle").tracker == "oracle"


def test_records_are_frozen_and_compare_by_value() -> None:
    a = LabelJobConfig(out="/o", detector="simulated")
    assert a == dataclasses.replace(a) and hash(a) == hash(dataclasses.replace(a))
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.workers = 2  # type: ignore[misc]  # writing to a frozen record is what this checks


# --------------------------------------------------------------------------- training settings
# TrainConfig is declared once (trackref3d.field.config); `train`, `train-bulk` (through
# TrainJobConfig, which embeds it) and the service's TrainOptions are derived from it.

TRAIN_REQUIRED = ["--dataset", "/d/s", "--out", "/f/field.pt"]


def _click(command):
    """The click command of a typer command function (``options_command``'s output)."""
    single = typer.Typer()
    single.command()(command)
    return get_command(single)


def _parse(cmd, record, argv):
    """The record the command line ``argv`` gives ``record`` through the command ``cmd``."""
    ctx = cmd.make_context(cmd.name or "command", list(argv))
    fields = [f for f in option_fields(record) if f.name in ctx.params]
    return from_dict(record, option_values(fields, {f.name: ctx.params[f.name] for f in fields}))


def _argv_of(record, f) -> list[str]:
    """What :func:`to_argv` writes for option ``f`` of ``record`` alone."""
    argv = to_argv(record)
    if f.base is bool:
        return [a for a in argv if a in (f.flag, "--no-" + f.flag[2:])]
    return argv[argv.index(f.flag) : argv.index(f.flag) + 2] if f.flag in argv else []


def _wants(record):
    """``(option, value)``: for each option of ``record`` a value other than its default, and None as
    well where None is a value (``int | None``) and not the default."""
    for f in option_fields(record):
        if f.base is int and f.default is not None:
            yield f, int(f.default) + 1
        else:
            yield f, _away(f) if f.base in (bool, int, float) else {"objective": "descriptions-only"}.get(f.name, "other-spec")
        if f.optional and f.default is not None:
            yield f, None


def unreachable(record, commands, model, job) -> list[str]:
    """Each option of ``record`` that cannot be set to the values :func:`_wants` gives from each
    of ``commands`` (``(name, click command, required argv, record the command makes, the record of
    ``record``'s values in it)``) and from the API model ``model`` (the options of records ``job``)."""
    problems = []
    for f, want in _wants(record):
        original = from_dict(record, {f.name: want})
        for name, cmd, required, made, part in commands:
            try:
                got = getattr(part(_parse(cmd, made, [*required, *_argv_of(original, f)])), f.name)
            except Exception as exc:  # noqa: BLE001 - any failure is the finding
                problems.append(f"{name}: cannot set {f.name} to {want!r} ({type(exc).__name__}: {exc})")
                continue
            if got != want:
                problems.append(f"{name}: {f.name} set to {want!r} gives {got!r}")
        try:
            body = model(**{f.name: want}).model_dump(mode="json")
            got = getattr(from_dict(job, body).training, f.name)
        except Exception as exc:  # noqa: BLE001 - any failure is the finding
            problems.append(f"{model.__name__}: cannot set {f.name} to {want!r} ({type(exc).__name__}: {exc})")
            continue
        if got != want:
            problems.append(f"{model.__name__}: {f.name} set to {want!r} gives {got!r}")
    return problems


def _train_commands():
    group = get_command(app)
    assert isinstance(group, TyperGroup)
    return [
        ("train", group.commands["train"], TRAIN_REQUIRED, TrainConfig, lambda c: c),
        ("train-bulk", group.commands["train-bulk"], ["--datasets", "/d"], TrainJobConfig, lambda j: j.training),
    ]


def test_every_training_setting_is_settable_from_train_train_bulk_and_the_service():
    assert len(option_fields(TrainConfig)) == len(dataclasses.fields(TrainConfig)) >= 30
    assert not unreachable(TrainConfig, _train_commands(), models.TrainOptions, TrainJobConfig)
    # the embedded settings are the job's own options, next to the job's (no copy of any of them)
    job = {f.name for f in option_fields(TrainJobConfig)}
    assert {f.name for f in option_fields(TrainConfig)} <= job and {"retries", "gpus_per_task"} <= job


@dataclasses.dataclass(frozen=True)
class Capped:
    """A record made to break the reachability check: None is not its default and 0 does not lift it."""

    cap: int | None = option(5, "At most this many.", minimum=1)


@dataclasses.dataclass(frozen=True)
class CappedJob:
    training: Capped = embed(Capped)


def test_the_reachability_check_finds_a_setting_a_command_or_the_service_lacks():
    from pydantic import create_model

    from services.models import Strict, options_model
    from trackref3d.cli._options import options_command, typer_parameter

    names = [f.name for f in option_fields(TrainConfig)]
    partial = _click(options_command(TrainConfig, lambda values: None, name="partial", doc="", only=names[1:]))
    found = unreachable(TrainConfig, [("partial", partial, [], TrainConfig, lambda c: c)], models.TrainOptions, TrainJobConfig)
    assert len(found) == 1 and found[0].startswith(f"partial: cannot set {names[0]}"), found

    full = options_model("Full", TrainJobConfig, "")
    lacking = create_model(
        "Lacking", __base__=Strict, **{k: (v.annotation, v) for k, v in full.model_fields.items() if k != "tau"}
    )
    found = unreachable(TrainConfig, [], lacking, TrainJobConfig)
    assert len(found) == 1 and found[0].startswith("Lacking: cannot set tau"), found

    # an optional bound set by default that 0 does not lift: None cannot be written on the command line
    cmd = _click(options_command(Capped, lambda values: None, name="capped", doc=""))
    found = unreachable(
        Capped, [("capped", cmd, [], Capped, lambda c: c)], options_model("CappedOptions", CappedJob, ""), CappedJob
    )
    assert found == ["capped: cap set to None gives 5"], found
    assert typer_parameter(option_fields(Capped)[0]).default == 5


def test_train_argv_to_record_to_service_json_to_record_and_ray_argv():
    original = _non_defaults(TrainConfig)
    train, bulk = _train_commands()
    config = _parse(train[1], TrainConfig, [*TRAIN_REQUIRED, *to_argv(original)])
    assert config == original
    # lifted bounds travel as None in the JSON and as 0 on the command line
    assert (
        config.max_steps is None
        and config.train_size is None
        and "0" == to_argv(config)[to_argv(config).index("--max-steps") + 1]
    )
    body = models.TrainOptions(**as_dict(TrainJobConfig(training=config))).model_dump(mode="json")
    job = from_dict(TrainJobConfig, body)
    assert job.training == config
    assert _parse(bulk[1], TrainJobConfig, ["--datasets", "/d", *to_argv(job)]) == job
    # the service takes 0 for a lifted bound as the command line does
    assert from_dict(TrainJobConfig, models.TrainOptions(max_views=0).model_dump(mode="json")).training.max_views is None


def test_train_help_shows_the_settings_defaults():
    params = _cli_params("train")
    for f in option_fields(TrainConfig):
        param = params[f.name]
        assert f.flag in param.opts and param.default == f.default and param.help.startswith(f.info.help), f.name
        if f.info.unbounded is not None:
            assert f" 0: {f.info.unbounded}." in param.help, f.name
    # the flags users' scripts pass keep their names
    opts = {o for p in params.values() for o in [*p.opts, *p.secondary_opts]}
    assert {"--pixels", "--no-aliases", "--train-size", "--max-views", "--max-steps", "--resume", "--overwrite"} <= opts
    assert {"--dataset", "--out", "--scene", "--views", "--cache", "--device"} <= opts


def restated(source: str, record: type, where: str = "<source>") -> list[str]:
    """Where ``source`` writes one of ``record``'s options itself: a string that is its flag or its
    name (a hand-written typer option, a dict of its keyword arguments) or a parameter named after it
    (whose default would be a second one)."""
    fields = option_fields(record)
    flags = {f.flag for f in fields} | {"--no-" + f.flag[2:] for f in fields if f.base is bool}
    names = {f.name for f in fields}
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in flags | names:
            out.append(f"{where}:{node.lineno}: writes {node.value!r} of {record.__name__}")
        elif isinstance(node, ast.arg) and node.arg in names:
            out.append(f"{where}:{node.lineno}: parameter {node.arg!r} restates {record.__name__}.{node.arg}")
    return out


def test_no_training_setting_or_default_is_written_twice():
    root = Path(__file__).resolve().parents[1]
    for rel in ("trackref3d/cli/field.py", "trackref3d/cli/_options.py", "services/models.py", "jobs/train_fields.py"):
        assert not restated((root / rel).read_text(), TrainConfig, rel)
    for f in option_fields(TrainConfig):  # the help leaves the default to the field (typer shows it)
        assert not re.search(r"\bdefault\b", f.info.help), (f.name, f.info.help)


def test_the_restatement_check_finds_a_hand_written_setting():
    source = (
        "import typer\n"
        "def train(seed: int = 0, pixels=typer.Option(None, '--pixels'), flag=typer.Option(True, '--no-aliases')):\n"
        "    return {'max_views': 64}\n"
    )
    found = restated(source, TrainConfig)
    assert any("parameter 'seed'" in p for p in found)
    assert any("'--pixels'" in p for p in found) and any("'--no-aliases'" in p for p in found)
    assert any("'max_views'" in p for p in found)
    assert restated("def train(dataset: str, out: str):\n    return dataset\n", TrainConfig) == []


def test_zero_lifts_a_declared_bound_everywhere_and_only_there():
    assert TrainConfig(max_steps=0) == TrainConfig(max_steps=None) and TrainConfig(max_steps=0).max_steps is None
    with pytest.raises(ConfigError) as exc:
        TrainConfig(epochs=0)  # epochs has no such bound: 0 is refused
    assert exc.value.where == "--epochs"
    with pytest.raises(ConfigError, match="or 0: every training view"):
        TrainConfig(max_views=-3)
    schema = models.TrainOptions.model_json_schema()["properties"]
    assert "0 or null: full resolution" in schema["train_size"]["description"]
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        models.TrainOptions(train_size=-1)
    with pytest.raises(ValidationError):
        models.TrainOptions(epochs=0)
