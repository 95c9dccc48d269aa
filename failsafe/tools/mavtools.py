"""Run pymavlink's own log tools (``mavlogdump.py``, ``mavgraph.py``, ...) with the project's dialect.

    failsafe logdump LOG [mavlogdump options]       # = mavlogdump.py --dialect birotor LOG
    failsafe mavtool mavgraph.py LOG 'ESC_STATUS.rpm[0]' [options]

pymavlink loads a dialect only as a module of its own package
(``mavutil.set_dialect`` imports ``pymavlink.dialects.v20.<name>``), so an unchanged
``mavlogdump.py`` shows ESC_INFO (290) and ESC_STATUS (291) as ``UNKNOWN_290`` /
``UNKNOWN_291``: no pymavlink release up to 2.4.50 ships them in any dialect.  This
adds this folder (which holds the generated ``birotor.py``) to that package's search
path *in this process only*, sets ``MAVLINK20=1`` and ``MAVLINK_DIALECT=birotor``, and
runs the tool from the installed pymavlink with ``--dialect birotor``.  Nothing is
written into site-packages.
"""

from __future__ import annotations

import os
import runpy
import sys
from pathlib import Path

DIALECT = "birotor"
HERE = Path(__file__).resolve().parents[1] / "mavlink"  # the dialect (failsafe/mavlink/)


def register_dialect() -> None:
    """Make ``pymavlink.dialects.v20.birotor`` importable (this process only)."""
    os.environ["MAVLINK20"] = "1"
    os.environ["MAVLINK_DIALECT"] = DIALECT
    import pymavlink.dialects.v20 as v20

    if str(HERE) not in v20.__path__:
        v20.__path__.append(str(HERE))


def _restore_plot_date() -> None:
    """pymavlink 2.4.50's ``mavgraph.py`` draws with ``Axes.plot_date``, which matplotlib 3.11
    removed; its documented replacement is ``plot`` with a date x axis.  Supply that, in this
    process only, when the installed matplotlib lacks it."""
    from matplotlib.axes import Axes

    if hasattr(Axes, "plot_date"):
        return

    def plot_date(self, x, y, fmt="o", tz=None, xdate=True, ydate=False, **kwargs):
        if xdate:
            self.xaxis_date(tz)
        if ydate:
            self.yaxis_date(tz)
        return self.plot(x, y, fmt, **kwargs)

    Axes.plot_date = plot_date


class ToolError(ValueError):
    pass


def tool_path(name: str) -> Path:
    import pymavlink

    tools = Path(pymavlink.__file__).resolve().parent / "tools"
    stem = name.removesuffix(".py")
    path = tools / f"{stem}.py"
    if not path.is_file() or stem.startswith("_"):
        have = ", ".join(sorted(p.name for p in tools.glob("mav*.py")))
        raise ToolError(f"pymavlink tool {name!r} not found (allowed: one of {have})")
    return path


def run_tool(name: str, argv: list[str]) -> int:
    """Run pymavlink's tool ``name`` with ``argv``, with the birotor dialect; its exit status."""
    path = tool_path(name)
    register_dialect()
    if path.stem == "mavgraph":
        _restore_plot_date()
    args = list(argv)
    if not any(a == "--dialect" or a.startswith("--dialect=") for a in args):
        args = ["--dialect", DIALECT, *args]
    old = sys.argv
    sys.argv = [str(path), *args]
    try:
        runpy.run_path(str(path), run_name="__main__")
    except SystemExit as exc:
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    finally:
        sys.argv = old
    return 0
