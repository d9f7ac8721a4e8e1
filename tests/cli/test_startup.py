"""What a command imports, and the YAML loader's two parsers.

Import cost is measured by benchmarks/bench_startup.py; these tests only check WHICH heavy
modules a command pulls in, which does not depend on the machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from nncert_cli.errors import SpecError
from nncert_cli.spec import loader as spec_module

ROOT = Path(__file__).resolve().parents[2]


def _imported_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", f"{code}\nimport sys; print(' '.join(sys.modules))"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    return set(out.stdout.split())


def test_help_imports_neither_torch_nor_scipy_optimize():
    code = (
        "import sys; sys.argv = ['nncert', '--help']\n"
        "from nncert_cli.cli.main import main\n"
        "try:\n    main()\nexcept SystemExit:\n    pass"
    )
    mods = _imported_after(code)
    assert "click" in mods  # the check itself works: the CLI was loaded
    assert "torch" not in mods
    assert "scipy.optimize" not in mods
    # The listing comes from main.COMMANDS: no command module, hence no numpy or rich either.
    assert not {"numpy", "rich", "nncert_cli.cli.app"} & mods
    assert not any(m.endswith("_cmd") for m in mods)


def test_the_listing_names_every_command_with_its_own_line():
    from click.testing import CliRunner

    from nncert_cli.cli import main as main_module

    out = CliRunner().invoke(main_module.main, ["--help"]).output
    listed = out.split("Commands:")[1].split()
    for name, (module, line) in main_module.COMMANDS.items():
        command = main_module.main.get_command(None, name)
        assert command.name == name and command.callback.__module__ == module
        assert command.get_short_help_str(limit=200) == line  # what `nncert COMMAND --help` users see agrees
        assert name in listed and " ".join(line.split()) in " ".join(out.split())
    assert main_module.main.get_command(None, "certfy") is None


def test_ksearch_imports_scipy_optimize_only_when_searching():
    mods = _imported_after("import nncert_cli.levels.ksearch")
    assert "nncert_cli.levels.ksearch" in mods and "scipy.optimize" not in mods


def test_cli_defaults_to_one_blas_thread_but_keeps_the_users_choice():
    code = (
        "import os; os.environ['OPENBLAS_NUM_THREADS'] = '3'\nimport nncert_cli.cli\n"
        "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['MKL_NUM_THREADS'])"
    )
    env_free = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env_free, check=True
    )
    assert out.stdout.split() == ["3", "1"]


@pytest.mark.parametrize("path", sorted((ROOT / "specs").glob("*.yaml")) + [ROOT / "nncert_cli/data/cartpole.yaml"])
def test_both_parsers_read_every_shipped_spec_alike(path):
    text = path.read_text()
    assert yaml.load(text, Loader=spec_module._SpecLoader) == yaml.load(text, Loader=spec_module._PySpecLoader)


@pytest.mark.skipif(not getattr(yaml, "__with_libyaml__", False), reason="PyYAML without libyaml")
def test_libyaml_loader_keeps_the_checks(tmp_path):
    assert issubclass(spec_module._SpecLoader, yaml.CSafeLoader)
    text = "a: 1e-3\nb: 1\n"
    assert yaml.load(text, Loader=spec_module._SpecLoader) == {"a": 1e-3, "b": 1}  # a YAML 1.2 float
    with pytest.raises(yaml.constructor.ConstructorError, match="duplicate key 'b'"):
        yaml.load("b: 1\nb: 2\n", Loader=spec_module._SpecLoader)
    with pytest.raises(yaml.constructor.ConstructorError):
        yaml.load("!!python/object:os.system x\n", Loader=spec_module._SpecLoader)
    bad = tmp_path / "bad.yaml"
    bad.write_text("plant:\n  A: [1, 2\n")
    with pytest.raises(SpecError, match="malformed YAML at line 3"):
        spec_module.read_spec_yaml(bad)
