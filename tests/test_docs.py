"""The generated docs are current: the configuration references are what the commands print, as fresh processes."""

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
