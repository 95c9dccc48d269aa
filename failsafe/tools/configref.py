"""The configuration reference, generated from the config dataclasses' specs and the shipped files' comments.

As PX4 generates its parameter reference from the parameter metadata: every key of a config file is a
field of a frozen dataclass declared with :func:`failsafe.model.specs.spec` (its type, range, choices,
unit and default), and every shipped file gives each value a comment with its unit and source.  This
module joins the two into one Markdown table per file (``failsafe config-reference``, ``sitl
config-reference``); a test keeps docs/configuration.md equal to what they print.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from dataclasses import dataclass
from pathlib import Path

from failsafe.model.specs import allowed_text

_KEY_LINE = re.compile(r"^(?P<key>[A-Za-z_][\w.]*)\s*=\s*(?P<rest>.*)$")
_TABLE = re.compile(r"^\[\[?\s*(?P<name>[\w.]+)\s*\]\]?")


@dataclass(frozen=True)
class FieldDoc:
    key: str  # dotted, as written in the file (an array of tables as name[].key)
    type: str
    allowed: str
    default: str  # "required" when the file must give it


def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return f"{_type_name(inner[0])} (optional)"
    if origin is tuple:
        return f"array of {_type_name(typing.get_args(tp)[0])}"
    if dataclasses.is_dataclass(tp):
        return "table"
    return getattr(tp, "__name__", str(tp))


def describe(cls, prefix: str = "") -> list[FieldDoc]:
    """Every key of the config dataclass ``cls``, nested tables flattened to dotted keys."""
    hints = typing.get_type_hints(cls)
    out: list[FieldDoc] = []
    for f in dataclasses.fields(cls):
        if not f.init or f.name == "base_dir":
            continue
        tp = hints[f.name]
        inner = tp
        if typing.get_origin(tp) in (typing.Union, types.UnionType):
            inner = next(a for a in typing.get_args(tp) if a is not type(None))
        elem = typing.get_args(inner)[0] if typing.get_origin(inner) is tuple else None
        if dataclasses.is_dataclass(inner):
            out += describe(inner, f"{prefix}{f.name}.")
            continue
        if elem is not None and dataclasses.is_dataclass(elem):
            out += describe(elem, f"{prefix}{f.name}[].")
            continue
        if f.default is not dataclasses.MISSING:
            default = repr(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            default = repr(f.default_factory())
        else:
            default = "required"
        out.append(FieldDoc(prefix + f.name, _type_name(tp), allowed_text(dict(f.metadata)), default))
    return out


def file_comments(path: str | Path) -> dict[str, tuple[str, str]]:
    """(value as written, comment) of every key of a shipped TOML file, by dotted key (the comment lines
    indented under a key continue its comment; for an array of tables, the first table's)."""
    out: dict[str, tuple[str, str]] = {}
    table, last, block = "", None, []
    for raw in Path(path).read_text().splitlines():
        line = raw.strip()
        if not line:
            last, block = None, []
            continue
        m = _TABLE.match(line)
        if m:
            array = line.startswith("[[")
            table = m.group("name") + ("[]" if array else "")
            last, block = None, []
            continue
        if line.startswith("#"):
            if last is not None and raw.startswith(" "):  # a continuation of the key's comment
                value, comment = out[last]
                out[last] = (value, f"{comment} {line.lstrip('#').strip()}".strip())
            else:  # a block above the next key: its comment when it has none of its own
                block.append(line.lstrip("#").strip())
            continue
        m = _KEY_LINE.match(line)
        if not m:
            continue
        value, _, comment = _split_comment(m.group("rest"))
        key = f"{table}.{m.group('key')}" if table else m.group("key")
        last = None
        if key not in out:
            out[key] = (value.strip(), comment.strip() or " ".join(block))
            last = key
        block = []
    return out


def _split_comment(rest: str) -> tuple[str, str, str]:
    """``value # comment`` outside of quotes."""
    quote = None
    for i, ch in enumerate(rest):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            return rest[:i], "#", rest[i + 1 :]
    return rest, "", ""


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def markdown_table(cls, shipped: str | Path, title: str, note: str = "") -> str:
    """One section: every key of ``cls``, with the value and the comment of the shipped file ``shipped``."""
    comments = file_comments(shipped)
    lines = [f"## {title}", ""]
    if note:
        lines += [note, ""]
    lines += ["| key | type | allowed | default | shipped | unit and source |", "|---|---|---|---|---|---|"]
    for fd in describe(cls):
        value, comment = comments.get(fd.key, ("", ""))
        lines.append(f"| `{fd.key}` | {fd.type} | {_cell(fd.allowed)} | {_cell(fd.default)} | "
                     f"{_cell(f'`{value}`' if value else '')} | {_cell(comment)} |")  # fmt: skip
    return "\n".join(lines) + "\n"


HEADER = """# Configuration reference

Generated by `{command}` from the config dataclasses (every key's type, range, choices, unit and
default: `failsafe/model/specs.py`'s `spec`) and the shipped files (each value's comment gives its unit and
its source).  Do not edit by hand: a test regenerates it.  Unknown keys are refused, and a bad value is
refused with the file, the key, the value and what is allowed.  A path may name a shipped file as
`failsafe:PATH` or `sitl:PATH`; paths the daemon reads are relative to the file they are written in,
paths it writes (flight logs, the state file) to its working directory.

"""


def daemon_reference() -> str:
    """The daemon's files: its config, an airframe, the controller gains, the flyability limits."""
    from failsafe.control.controllers.paper_pid import PaperPidGains
    from failsafe.control.controllers.reduced_attitude import ReducedAttitudeGains
    from failsafe.core.settings import FailsafeSettings
    from failsafe.model.airframe import Airframe
    from failsafe.model.flyability import FlyabilityLimits
    from failsafe.model.resources import data_file

    parts = [
        HEADER.format(command="failsafe config-reference"),
        markdown_table(
            FailsafeSettings,
            data_file("failsafe", "failsafe.toml"),
            "The daemon: `failsafe:failsafe.toml`",
            "`failsafe run --config FILE`.  `failsafe:failsafe_ardupilot.toml` and `failsafe:failsafe_px4_dds.toml` "
            "are the same keys for ArduCopter and for PX4 v1.15+ over DDS (the `[px4_dds]` table).",
        ),  # fmt: skip
        markdown_table(
            Airframe,
            data_file("failsafe", "airframes", "paper_x.toml"),
            "An airframe: `failsafe:airframes/paper_x.toml`",
            "The vehicle the daemon flies (`airframe` in the daemon's config); the opposite motors, the allocation, "
            "the drag-torque signs and the rotor momentum are derived from the motors' geometry.",
        ),  # fmt: skip
        markdown_table(
            ReducedAttitudeGains,
            data_file("failsafe", "controllers", "reduced_attitude.toml"),
            "The reduced-attitude loop's gains: `failsafe:controllers/reduced_attitude.toml`",
        ),  # fmt: skip
        markdown_table(
            PaperPidGains,
            data_file("failsafe", "controllers", "paper_pid.toml"),
            "The paper's PID: `failsafe:controllers/paper_pid.toml`",
        ),
        markdown_table(
            FlyabilityLimits,
            data_file("failsafe", "flyability.toml"),
            "The flyability limits: `failsafe:flyability.toml`",
            "What `failsafe airframe FILE` judges an airframe against.",
        ),  # fmt: skip
    ]
    return "\n".join(parts)


def emit(text: str, out: str | None) -> int:
    """A ``config-reference`` command's output: to the file ``out`` (saying so), else to stdout."""
    if out:
        Path(out).write_text(text)
        print(f"wrote {out}")
    else:
        print(text, end="")
    return 0
