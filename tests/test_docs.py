"""The generated docs are current: the configuration references are what the commands print, as fresh processes;
the Lua applet's parameters are the same in its code, its @Param blocks and its page."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import ROOT

BIN = Path(sys.executable).parent


@pytest.mark.parametrize(("tool", "doc"), [("failsafe", "configuration.md"), ("sitl", "sitl-configuration.md")])
def test_the_configuration_reference_is_what_the_command_prints(tool, doc, tmp_path):
    r = subprocess.run([str(BIN / tool), "config-reference"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    committed = (ROOT / "docs" / doc).read_text()
    assert r.stdout == committed, f"docs/{doc} is stale: run {tool} config-reference --out docs/{doc}"
    out = tmp_path / doc
    r = subprocess.run([str(BIN / tool), "config-reference", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and out.read_text() == committed and f"wrote {out}" in r.stdout


def test_every_key_of_the_shipped_daemon_config_is_in_the_reference():
    """Nothing the daemon reads is left out (the reference walks the dataclasses, the file gives the values)."""
    import tomllib

    from failsafe.model.resources import data_file

    text = (ROOT / "docs" / "configuration.md").read_text()

    def keys(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from keys(v, f"{prefix}{k}.")
            else:
                yield prefix + k

    for key in keys(tomllib.loads(data_file("failsafe", "failsafe_px4_dds.toml").read_text())):
        assert f"| `{key}` |" in text, key


def test_the_lua_applet_s_parameters_match_its_param_blocks_and_its_page():
    """birotor_failsafe.lua's add(...) calls, its @Param blocks (ArduPilot's applet convention) and the table of
    birotor_failsafe.md name the same parameters, with the same defaults in the script and on the page."""
    import re

    from failsafe.model.resources import data_file

    lua = data_file("failsafe", "ardupilot/birotor_failsafe.lua").read_text()
    page = data_file("failsafe", "ardupilot/birotor_failsafe.md").read_text()
    added = {f"BRF_{name}": float(default) for name, default in re.findall(r'= add\(\d+, "(\w+)", ([\d.]+)\)', lua)}
    blocks = set(re.findall(r"@Param: (BRF_\w+)", lua))
    table = {name: float(default) for name, default in re.findall(r"^\| `(BRF_\w+)` \| ([\d.]+) \|", page, re.M)}
    assert added and set(added) == blocks == set(table), (sorted(added), sorted(blocks), sorted(table))
    assert added == table, (added, table)
    (size,) = re.findall(r"param:add_table\(PARAM_KEY, PREFIX, (\d+)\)", lua)
    assert len(added) <= int(size), f"the parameter table holds {size}, the script adds {len(added)}"
