"""Generate the reference docs from the code: ``docs/cli.md``, ``docs/api.md`` and ``docs/openapi.json``.

``docs/cli.md`` walks the typer app (:data:`trackref3d.cli.app`, through ``typer.main.get_command``):
every command and sub-command in the app's order, with its arguments and options (type, default,
help). ``docs/api.md`` and ``docs/openapi.json`` come from the job service's OpenAPI spec
(``services.app.create_app(...).openapi()``, built against an in-memory SQLite store: no Ray, no
port, no file). The output depends only on the code: no terminal width, colour, environment or
machine enters it.

    .venv/bin/python docs/generate_reference.py          # (re)write the three files
    .venv/bin/python docs/generate_reference.py --check  # exit 1 with a unified diff when they are stale

``tests/test_reference_docs.py`` runs :func:`render` and fails when the committed files differ.
"""

from __future__ import annotations

import argparse
import difflib
import inspect
import json
import re
import sys
from collections.abc import Iterable, Sequence
from enum import Enum
from pathlib import Path
from typing import Any

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
# The tree this script lies in is the one documented, even where another checkout is the installed
# (editable) one: a scratch copy documents its own code.
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CLI_MD, API_MD, OPENAPI_JSON = "docs/cli.md", "docs/api.md", "docs/openapi.json"
REGENERATE = ".venv/bin/python docs/generate_reference.py"
BANNER = (
    "<!-- Generated from {source} by docs/generate_reference.py; do not edit by hand.\n"
    f"     Regenerate with `make docs` (or `{REGENERATE}`); tests/test_reference_docs.py checks it is current. -->"
)

# -- Markdown helpers

_CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.S)
_LONE_UNDERSCORE = re.compile(r"(?<![A-Za-z0-9])_|_(?![A-Za-z0-9])")


def _escape_plain(text: str) -> str:
    """Escape what Markdown (GitHub's) would read as HTML, emphasis or a table cell's end."""
    text = text.replace("\\", "\\\\").replace("*", "\\*").replace("<", "&lt;").replace(">", "&gt;").replace("|", "\\|")
    # An underscore between two letters never starts emphasis; one at a word's edge may (``/_cache``).
    return _LONE_UNDERSCORE.sub(r"\\_", text)


def md(text: str) -> str:
    """``text`` as Markdown: code spans (single or double backticks) kept, the rest escaped."""
    out, pos = [], 0
    for m in _CODE_SPAN.finditer(text):
        out.append(_escape_plain(text[pos : m.start()]))
        out.append(m.group(0).replace("|", "\\|"))  # GitHub's tables split on | even inside code spans
        pos = m.end()
    out.append(_escape_plain(text[pos:]))
    return "".join(out)


def code(text: str) -> str:
    """``text`` as one inline code span (for tables: ``|`` escaped)."""
    ticks = "``" if "`" in text else "`"
    pad = " " if text.startswith("`") or text.endswith("`") else ""
    return f"{ticks}{pad}{text}{pad}{ticks}".replace("|", "\\|")


def cell(text: str) -> str:
    """Markdown ``text`` fitted in one table cell: paragraphs joined with ``<br>``, lines with spaces."""
    paragraphs = [" ".join(p.split()) for p in re.split(r"\n\s*\n", text.strip())]
    return "<br>".join(p for p in paragraphs if p)


def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(cell(c) or " " for c in row) + " |" for row in rows]
    return lines


def anchor(*parts: str) -> str:
    """An explicit HTML anchor id (stable, whatever the renderer's own heading ids)."""
    return re.sub(r"[^a-z0-9]+", "-", "-".join(parts).lower()).strip("-")


def prose(text: str) -> str:
    """A docstring or description as Markdown paragraphs."""
    paragraphs = [" ".join(p.split()) for p in re.split(r"\n\s*\n", inspect.cleandoc(text))]
    return "\n\n".join(md(p) for p in paragraphs if p)


def machine_neutral(text: str) -> str:
    """Replace this machine's checkout and home folder, should the code ever print them, by stable names."""
    for path, name in ((str(ROOT), "<repo>"), (str(Path.home()), "~")):
        if len(path) > 1:
            text = text.replace(path, name)
    return text


# -- The CLI


def plain_help(text: str | None) -> str:
    """Help as the terminal shows it, without rich markup: typer's rich mode reads ``[bold]...[/]``
    as styles and cuts the help at ``\\f``."""
    if not text:
        return ""
    from rich.errors import MarkupError
    from rich.text import Text

    text = inspect.cleandoc(text.split("\f", 1)[0]).replace("\b\n", "").replace("\b", "")
    try:
        return Text.from_markup(text, emoji=False).plain
    except MarkupError:  # not markup after all (an unmatched [/...]): shown as written
        return text


def _number(value: Any) -> str:
    return str(int(value)) if isinstance(value, float) and value.is_integer() and not isinstance(value, bool) else str(value)


def cli_type(param: Any, ctx: Any) -> str:
    """The value an option or argument takes: typer's own type label (``int``, ``str``, ``a|b``),
    with its bounds, ``flag`` for booleans without a value and ``repeatable`` for lists."""
    from typer.core import TyperOption

    if isinstance(param, TyperOption) and param.is_flag:
        return "flag"
    label = param.display_type(ctx).strip("<>")
    label = re.sub(r"^(\w+) range$", r"\1", label)
    if param.multiple and label.startswith("list[") and label.endswith("]"):
        label = label[5:-1]  # a repeated option takes one value each time
    bounds = [
        f">= {_number(param.min)}" if param.min is not None else "",
        f"<= {_number(param.max)}" if param.max is not None else "",
    ]
    if param.min is not None and param.max is not None:
        bounds = [f"{_number(param.min)} to {_number(param.max)}"]
    text = code(label) + "".join(f", {b}" for b in bounds if b)
    if param.multiple or (param.nargs != 1):
        text += ", repeatable"
    return text


def _default_value(value: Any) -> str:
    if isinstance(value, Enum):
        value = value.value
    if isinstance(value, (list, tuple)):
        return ", ".join(_default_value(v) for v in value) if value else "—"
    return code(str(value))


def cli_default(param: Any) -> str:
    """The declared default, never one computed on this machine: a callable default is named as such,
    and a ``show_default`` string (what the code chose to show) is used as written."""
    from typer.core import TyperOption

    if param.required:
        return "*required*"
    if isinstance(param.show_default, str):
        return md(plain_help(param.show_default))
    default = param.default
    if callable(default) and not isinstance(default, type):
        return "*computed when the command runs*"
    if isinstance(param, TyperOption) and param.is_flag:
        if param.secondary_opts:
            return code(param.opts[0] if default else param.secondary_opts[0])
        return "off" if not default else "on"
    if default is None:
        return "—"
    return _default_value(default)


def cli_help(param: Any) -> str:
    help_text = md(plain_help(getattr(param, "help", None)))
    envvar = param.envvar
    if envvar:
        names = [envvar] if isinstance(envvar, str) else list(envvar)
        help_text += (" " if help_text else "") + "Environment: " + ", ".join(code(n) for n in names) + "."
    return help_text


def _argument_name(param: Any) -> str:
    return param.metavar or param.name.upper()


def _usage(path: str, command: Any) -> str:
    pieces = [path]
    if any(not p.hidden for p in command.params if p.param_type_name == "option") or command.add_help_option:
        pieces.append("[OPTIONS]")
    for p in command.params:
        if p.param_type_name == "argument" and not p.hidden:
            name = _argument_name(p) + ("..." if p.nargs == -1 else "")
            pieces.append(name if p.required else f"[{name}]")
    if hasattr(command, "commands"):
        pieces.append("COMMAND [ARGS]...")
    return " ".join(pieces)


def _subcommands(command: Any, ctx: Any) -> list[tuple[str, Any]]:
    if not hasattr(command, "commands"):
        return []
    found = ((name, command.get_command(ctx, name)) for name in command.list_commands(ctx))
    return [(name, sub) for name, sub in found if sub is not None and not sub.hidden]


def _summary(command: Any) -> str:
    text = plain_help(command.short_help) or plain_help(command.help)
    return " ".join(re.split(r"\n\s*\n", text)[0].split()) if text else ""


def _cli_section(path: str, command: Any, ctx: Any, level: int, out: list[str], toc: list[str]) -> None:
    toc.append(f"{'  ' * (level - 2)}- [{path}](#{anchor(path)})")
    out += ["", f'<a id="{anchor(path)}"></a>', "", f"{'#' * level} `{path}`", ""]
    help_text = plain_help(command.help) or plain_help(command.short_help)
    if command.deprecated:
        out += ["**Deprecated.**", ""]
    if help_text:
        out += [prose(help_text), ""]
    out += ["```text", _usage(path, command), "```"]
    params = [p for p in command.params if not p.hidden]
    arguments = [p for p in params if p.param_type_name == "argument"]
    options = [p for p in params if p.param_type_name == "option"]
    if arguments:
        rows = [[code(_argument_name(p)), cli_type(p, ctx), cli_default(p), cli_help(p)] for p in arguments]
        out += ["", "**Arguments**", "", *table(["Argument", "Type", "Default", "Description"], rows)]
    if options:
        rows = [
            [", ".join(code(o) for o in [*p.opts, *p.secondary_opts]), cli_type(p, ctx), cli_default(p), cli_help(p)]
            for p in options
        ]
        out += ["", "**Options**", "", *table(["Option", "Type", "Default", "Description"], rows)]
    subcommands = _subcommands(command, ctx)
    if subcommands:
        rows = [[f"[`{name}`](#{anchor(path, name)})", md(_summary(sub))] for name, sub in subcommands]
        out += ["", "**Commands**", "", *table(["Command", "Description"], rows)]
    if command.epilog:
        out += ["", prose(plain_help(command.epilog))]
    for name, sub in subcommands:
        sub_ctx = sub.context_class(sub, info_name=name, parent=ctx)
        _cli_section(f"{path} {name}", sub, sub_ctx, min(level + 1, 4), out, toc)


def render_cli() -> str:
    """``docs/cli.md``: the typer app's commands in its order (the order of ``trackref3d --help``)."""
    import typer

    from trackref3d.cli import app

    prog = "trackref3d"
    command = typer.main.get_command(app)
    ctx = command.context_class(command, info_name=prog)
    body: list[str] = []
    toc: list[str] = []
    _cli_section(prog, command, ctx, 2, body, toc)
    head = [
        BANNER.format(source="the typer app `trackref3d.cli.app`"),
        "",
        "# Command-line reference",
        "",
        "Every command and sub-command of `trackref3d`, in the order of `trackref3d --help`. Each also takes "
        "`--help`. Options marked *required* have no default; `—` means unset (the command then decides, as its "
        "description says). A `flag` takes no value.",
        "",
        *toc,
    ]
    return machine_neutral("\n".join([*head, *body]).rstrip() + "\n")


# -- The HTTP API


def build_openapi() -> dict[str, Any]:
    """The service's OpenAPI spec. The app is built on an in-memory SQLite store and never started: its
    runner (the Ray client) starts only in the app's lifespan, so neither Ray nor a port is touched."""
    from services.app import create_app
    from services.settings import ServiceSettings

    app = create_app(ServiceSettings(database_url="sqlite:///:memory:"))
    try:
        return app.openapi()
    finally:
        store = getattr(app.state, "store", None)
        if store is not None and hasattr(store, "close"):
            store.close()


def _ref_name(ref: str) -> str:
    return ref.rsplit("/", 1)[-1]


def _schema_link(name: str) -> str:
    return f"[{name}](#{anchor('schema', name)})"


def _variants(schema: dict[str, Any]) -> list[dict[str, Any]] | None:
    for key in ("anyOf", "oneOf"):
        if key in schema:
            return list(schema[key])
    if "allOf" in schema and len(schema["allOf"]) == 1:
        return list(schema["allOf"])
    return None


def schema_type(schema: dict[str, Any]) -> str:
    """A JSON schema's type in words: ``string``, ``array of string``, a link to a named schema, ``... or null``."""
    if "$ref" in schema:
        return _schema_link(_ref_name(schema["$ref"]))
    variants = _variants(schema)
    if variants is not None:
        kinds = [v for v in variants if v.get("type") != "null"]
        text = " or ".join(dict.fromkeys(schema_type(v) for v in kinds)) or "null"
        return text + (" or null" if len(kinds) < len(variants) else "")
    if "const" in schema:
        return code(json.dumps(schema["const"]))
    kind = schema.get("type")
    if isinstance(kind, list):
        return " or ".join(str(k) for k in kind)
    if kind == "array":
        items = schema.get("items")
        return "array of " + (schema_type(items) if isinstance(items, dict) and items else "any")
    if kind == "object":
        extra = schema.get("additionalProperties")
        if isinstance(extra, dict) and extra:
            return "object of " + schema_type(extra)
        return "object"
    if kind:
        return f"{kind} ({schema['format']})" if "format" in schema else str(kind)
    return "any"


def _bound(schema: dict[str, Any], value: Any) -> str:
    return _number(value) if schema.get("type") == "integer" else json.dumps(value)


def constraints(schema: dict[str, Any]) -> list[str]:
    """What a value must satisfy, from JSON schema keywords (the non-null variant's, for ``X or null``)."""
    variants = _variants(schema)
    if variants is not None:
        found: list[str] = []
        for v in variants:
            if v.get("type") != "null" and "$ref" not in v:
                found += [c for c in constraints(v) if c not in found]
                if v.get("description") and v.get("description") != schema.get("description"):
                    found.append("value: " + md(v["description"].rstrip(".")))
        return found
    out = []
    if "enum" in schema:
        out.append("one of " + ", ".join(code(json.dumps(v) if not isinstance(v, str) else v) for v in schema["enum"]))
    if "minimum" in schema and "maximum" in schema:
        out.append(f"{_bound(schema, schema['minimum'])} to {_bound(schema, schema['maximum'])}")
    else:
        for key, sign in (("minimum", ">="), ("maximum", "<=")):
            if key in schema:
                out.append(f"{sign} {_bound(schema, schema[key])}")
    for key, sign in (("exclusiveMinimum", ">"), ("exclusiveMaximum", "<")):
        if key in schema:
            out.append(f"{sign} {_bound(schema, schema[key])}")
    low, high = schema.get("minLength"), schema.get("maxLength")
    if low is not None or high is not None:
        out.append(
            "length " + (f"{low} to {high}" if low is not None and high is not None else f">= {low}" if low else f"<= {high}")
        )
    if "pattern" in schema:
        out.append("pattern " + code(schema["pattern"]))
    low, high = schema.get("minItems"), schema.get("maxItems")
    if low is not None or high is not None:
        out.append(
            "items " + (f"{low} to {high}" if low is not None and high is not None else f">= {low}" if low else f"<= {high}")
        )
    if schema.get("uniqueItems"):
        out.append("unique items")
    items = schema.get("items")
    if isinstance(items, dict) and "$ref" not in items:
        inner = ([md(items["description"].rstrip("."))] if items.get("description") else []) + constraints(items)
        if inner:
            out.append("each item: " + "; ".join(inner))
    return out


def _default(schema: dict[str, Any], required: bool) -> str:
    if "default" in schema:
        return code(json.dumps(schema["default"], sort_keys=True))
    return "" if required else "—"


def field_rows(schema: dict[str, Any]) -> list[list[str]]:
    required = set(schema.get("required", []))
    rows = []
    for name, prop in schema.get("properties", {}).items():
        rows.append(
            [
                code(name),
                schema_type(prop),
                "yes" if name in required else "no",
                _default(prop, name in required),
                md(prop.get("description", "")),
                "; ".join(constraints(prop)),
            ]
        )
    return rows


FIELD_HEADER = ["Field", "Type", "Required", "Default", "Description", "Constraints"]


def _object_lines(schema: dict[str, Any]) -> list[str]:
    """An object schema's fields as a table (with its description and whether other fields are refused)."""
    lines = []
    if schema.get("description"):
        lines += [prose(schema["description"]), ""]
    if schema.get("properties"):
        lines += table(FIELD_HEADER, field_rows(schema))
        if schema.get("additionalProperties") is False:
            lines += ["", "Other fields are refused (422)."]
    else:
        lines.append(f"Type: {schema_type(schema)}" + "".join(f"; {c}" for c in constraints(schema)) + ".")
    return lines


def _body_lines(schema: dict[str, Any], components: dict[str, Any]) -> list[str]:
    """A request body: its fields (a named schema's inline), or each variant of a discriminated union."""
    if "$ref" in schema:
        name = _ref_name(schema["$ref"])
        return [f"Schema {_schema_link(name)}:", "", *_object_lines(components[name])]
    variants = schema.get("oneOf") or schema.get("anyOf")
    if variants:
        key = schema.get("discriminator", {}).get("propertyName")
        lines = ["One of" + (f" (chosen by the field {code(key)}):" if key else ":")]
        for v in variants:
            ref = _ref_name(v["$ref"]) if "$ref" in v else None
            target = components[ref] if ref else v
            tag = target.get("properties", {}).get(key, {}).get("const") if key else None
            label = (f"{code(key)} = {code(json.dumps(tag))}: " if tag is not None else "") + (
                _schema_link(ref) if ref else schema_type(v)
            )
            lines += ["", f"- {label}", "", *("  " + line if line else "" for line in _object_lines(target))]
        return lines
    return _object_lines(schema)


def _auth(operation: dict[str, Any], spec: dict[str, Any]) -> str:
    requirements = operation.get("security", spec.get("security"))
    if not requirements:
        return "none"
    schemes = spec.get("components", {}).get("securitySchemes", {})
    words = []
    for requirement in requirements:
        for name in requirement or {"(anonymous)": []}:
            scheme = schemes.get(name, {})
            kind = (
                "bearer token (`Authorization: Bearer <token>`)" if scheme.get("scheme") == "bearer" else scheme.get("type", name)
            )
            words.append(f"{kind}, scheme {code(name)}")
    return " or ".join(words)


def _parameter_rows(operation: dict[str, Any]) -> list[list[str]]:
    rows = []
    for p in operation.get("parameters", []):
        schema = p.get("schema", {})
        description = p.get("description") or schema.get("description", "")
        rows.append(
            [
                code(p["name"]),
                p["in"],
                schema_type(schema),
                "yes" if p.get("required") else "no",
                _default(schema, bool(p.get("required"))),
                md(description),
                "; ".join(constraints(schema)),
            ]
        )
    return rows


def _response_rows(operation: dict[str, Any]) -> list[list[str]]:
    rows = []
    # By status (FastAPI lists the declared default first, then the extra ones as declared).
    for status, response in sorted(operation.get("responses", {}).items()):
        content = response.get("content", {})
        bodies = []
        for media, media_type in content.items():
            schema = media_type.get("schema")
            bodies.append(code(media) + (f": {schema_type(schema)}" if schema else ""))
        rows.append([code(status), md(response.get("description", "")), "<br>".join(bodies) or "no body"])
    return rows


METHODS = ("get", "put", "post", "delete", "patch", "head", "options", "trace")


def render_api(spec: dict[str, Any]) -> str:
    """``docs/api.md``: the routes in the app's order, then the schemas they name."""
    info = spec.get("info", {})
    # By name: the spec's own order follows how FastAPI happened to collect the models.
    components = dict(sorted(spec.get("components", {}).get("schemas", {}).items()))
    routes = [(m, path, op) for path, ops in spec.get("paths", {}).items() for m, op in ops.items() if m in METHODS]
    lines = [
        BANNER.format(source="the job service's OpenAPI spec (`services.app.create_app`, also in docs/openapi.json)"),
        "",
        f"# HTTP API reference: {md(info.get('title', ''))} {md(info.get('version', ''))}".rstrip(),
        "",
    ]
    if info.get("description"):
        lines += [prose(info["description"]), ""]
    lines += [
        f"OpenAPI {spec.get('openapi', '')}; the running service serves the same spec at `/openapi.json`. "
        "Errors are JSON bodies [ErrorBody](#schema-errorbody).",
        "",
        "## Routes",
        "",
        *table(
            ["Method", "Path", "Summary", "Auth"],
            [
                [
                    f"[{m.upper()}](#{anchor(m, path)})",
                    code(path),
                    md(op.get("summary", "")),
                    "token" if _auth(op, spec) != "none" else "none",
                ]
                for m, path, op in routes
            ],
        ),
    ]
    for method, path, op in routes:
        lines += ["", f'<a id="{anchor(method, path)}"></a>', "", f"### `{method.upper()} {path}`", ""]
        if op.get("summary"):
            lines += [
                f"**{md(op['summary'])}**" + (f" (tags: {', '.join(md(t) for t in op['tags'])})" if op.get("tags") else ""),
                "",
            ]
        if op.get("deprecated"):
            lines += ["**Deprecated.**", ""]
        if op.get("description"):
            lines += [prose(op["description"]), ""]
        lines.append(f"Auth: {_auth(op, spec)}.")
        if op.get("parameters"):
            header = ["Parameter", "In", "Type", "Required", "Default", "Description", "Constraints"]
            lines += ["", "**Parameters**", "", *table(header, _parameter_rows(op))]
        body = op.get("requestBody")
        if body:
            for media, media_type in body.get("content", {}).items():
                needed = "required" if body.get("required") else "optional"
                lines += ["", f"**Request body** ({code(media)}, {needed})", ""]
                lines += _body_lines(media_type.get("schema", {}), components)
        lines += ["", "**Responses**", "", *table(["Status", "Description", "Body"], _response_rows(op))]
    lines += [
        "",
        "## Schemas",
        "",
        "Request and response bodies, by name: " + ", ".join(_schema_link(n) for n in components) + ".",
    ]
    for name, schema in components.items():
        lines += ["", f'<a id="{anchor("schema", name)}"></a>', "", f"### `{name}`", "", *_object_lines(schema)]
    schemes = spec.get("components", {}).get("securitySchemes", {})
    if schemes:
        lines += ["", "## Security schemes", ""]
        rows = [[code(n), s.get("type", ""), s.get("scheme", ""), md(s.get("description", ""))] for n, s in schemes.items()]
        lines += table(["Name", "Type", "Scheme", "Description"], rows)
    return machine_neutral("\n".join(lines).rstrip() + "\n")


def render_openapi(spec: dict[str, Any]) -> str:
    return machine_neutral(json.dumps(spec, indent=2, sort_keys=True, ensure_ascii=False) + "\n")


# -- Entry point


def render() -> dict[str, str]:
    """The generated files' contents, by path relative to the repository root."""
    spec = build_openapi()
    return {CLI_MD: render_cli(), API_MD: render_api(spec), OPENAPI_JSON: render_openapi(spec)}


def stale(generated: dict[str, str], root: Path = ROOT) -> dict[str, str]:
    """For each file whose committed text differs from ``generated``: a unified diff (committed -> generated)."""
    diffs = {}
    for rel, text in generated.items():
        path = root / rel
        current = path.read_text(encoding="utf-8") if path.exists() else ""
        if current != text:
            diff = difflib.unified_diff(
                current.splitlines(keepends=True), text.splitlines(keepends=True), f"a/{rel} (committed)", f"b/{rel} (generated)"
            )
            diffs[rel] = "".join(diff) or f"{rel}: differs (line endings or a missing file)\n"
    return diffs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Generate docs/cli.md, docs/api.md and docs/openapi.json from the code.")
    parser.add_argument("--check", action="store_true", help="Write nothing; exit 1 with a diff when a file is out of date.")
    args = parser.parse_args(argv)
    generated = render()
    if args.check:
        diffs = stale(generated)
        for diff in diffs.values():
            sys.stdout.write(diff)
        if diffs:
            print(f"\n{', '.join(diffs)} out of date: run `{REGENERATE}` (or `make docs`)", file=sys.stderr)
            return 1
        return 0
    for rel, text in generated.items():
        path = ROOT / rel
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8", newline="\n")  # the same bytes on every platform
            print(f"wrote {rel}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
