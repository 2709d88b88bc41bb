"""One source of truth for job options: the records of trackref3d.pipeline.options, and the command
line, the service's request models and the Ray job's argv derived from them."""

from __future__ import annotations

import dataclasses

import pytest
from typer.core import TyperGroup
from typer.main import get_command

from services import models
from trackref3d.cli import app
from trackref3d.cli._options import option_values
from trackref3d.errors import ConfigError
from trackref3d.pipeline.options import LabelJobConfig, TrainJobConfig, as_dict, from_dict, option_fields, to_argv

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


def _non_defaults(record):
    """A record with every option away from its default (within its bounds)."""
    values = {}
    for f in option_fields(record):
        if f.base is bool:
            values[f.name] = not f.default
        elif f.info.many:
            values[f.name] = ("s0", "s1")
        elif f.base is int:
            values[f.name] = int(f.info.minimum or 0) + 2 if f.default in (None, 0, 1, 2, 3) else int(f.default) + 1
        elif f.base is float:
            values[f.name] = (f.default or 0.0) + 0.5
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
    return record(**values)


@pytest.mark.parametrize(("command", "record", "model"), JOBS, ids=[j[0] for j in JOBS])
def test_the_argv_of_a_record_parses_back_into_an_equal_record(command, record, model):
    for original in (
        _non_defaults(record),
        record(**{f.name: "/x" if f.info.kind == "uri" else "minilm" for f in option_fields(record) if f.required}),
    ):
        argv = to_argv(original)
        required = {"label-bulk": ["--scenes", "/s"], "train-bulk": ["--datasets", "/d"]}[command]
        cmd = get_command(app).commands[command]
        ctx = cmd.make_context(command, required + argv)
        fields = option_fields(record)
        parsed = record(**option_values(fields, {f.name: ctx.params[f.name] for f in fields}))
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
        (TrainJobConfig, {"objective": "mse"}, "--objective"),
        (TrainJobConfig, {"epochs": 0}, "--epochs"),
        (TrainJobConfig, {"gpus_per_task": -1}, "--gpus-per-task"),
    ],
)
def test_records_refuse_values_their_options_do_not_take(record, options, flag):
    required = {"out": "/tmp/out", "detector": "simulated"} if record is LabelJobConfig else {}
    with pytest.raises(ConfigError) as exc:
        record(**required, **options)
    assert exc.value.where == flag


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
