"""CLI error paths and exit codes of `nncert certify`.

Exit codes (nncert_cli/cli/main.py): 0 certified, 1 not certified or inconclusive, 2 bad input
(one line on stderr), 3 internal error (one line). With --json, stdout is one strict JSON
document whose status agrees with the exit code; the same run twice gives the same bytes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import zero_policy

from nncert_cli.certificates.methods import METHODS

EXIT_CODE = {"certified": 0, "not_certified": 1, "inconclusive": 1}


def strict_json(text: str) -> dict:
    """Parse one JSON document, refusing NaN / Infinity tokens (not strict JSON)."""

    def refuse(token):
        raise AssertionError(f"non-strict JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def assert_input_error(result, *expect: str) -> str:
    message = result.stderr.strip()
    assert result.exit_code == 2, (result.exit_code, message)
    assert result.stdout == ""
    assert "Traceback" not in result.stderr
    assert "\n" not in message and message.startswith("Error: "), message
    for text in expect:
        assert text in message, (text, message)
    return message


# ------------------------------------------------------------------------- option overrides
@pytest.mark.parametrize(
    "option,value,expect",
    [
        ("--w", "-1", "Invalid value for '--w': expected a nonnegative number, got -1"),
        ("--w", "nan", "Invalid value for '--w': expected a finite number, got nan"),
        ("--w", "inf", "Invalid value for '--w': expected a finite number, got inf"),
        ("--w", "-inf", "Invalid value for '--w': expected a finite number, got -inf"),
        ("--xlim", "0", "Invalid value for '--xlim': limits must be positive finite numbers, got '0'"),
        ("--xlim", "-5", "Invalid value for '--xlim': limits must be positive finite numbers, got '-5'"),
        ("--xlim", "nan", "Invalid value for '--xlim': limits must be positive finite numbers, got 'nan'"),
        ("--xlim", "inf", "Invalid value for '--xlim': limits must be positive finite numbers, got 'inf'"),
        ("--xlim", "10,20", "Invalid value for '--xlim': expected one limit, got 2"),
    ],
)
@pytest.mark.parametrize("as_json", [False, True], ids=["table", "json"])
def test_bad_option_value(option, value, expect, as_json, cli, case):
    result = cli("certify", case, f"{option}={value}", *(["--json"] if as_json else []))
    assert_input_error(result, expect)


@pytest.mark.parametrize(
    "args,expect",
    [
        (["--w", "abc"], "Invalid value for '--w'"),
        (["--xlim", ""], "Invalid value for '--xlim'"),
        (["--method", "magic"], "Invalid value for '--method'"),
        (["--frobnicate"], "No such option"),
        (["--w"], "Option '--w' requires an argument"),
    ],
)
def test_usage_error_exits_2(args, expect, cli, case):
    """click's own usage errors: exit 2 and an 'Error:' line (after click's usage hint), no traceback."""
    result = cli("certify", case, *args)
    assert result.exit_code == 2, result.stderr
    assert result.stdout == ""
    assert "Traceback" not in result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("Error: ") and expect in last, result.stderr


def test_second_spec_argument_is_a_usage_error(cli, case):
    result = cli("certify", case, case)
    assert result.exit_code == 2 and result.stdout == "" and "Traceback" not in result.stderr


def test_option_overrides_yaml(cli, make_case, tmp_path):
    """--w overrides attack.w_inf and --xlim the watched limit (spec units, as the JSON reports them)."""
    spec = make_case(tmp_path, spec={"attack": {"w_inf": 0.5}})
    doc = strict_json(cli("certify", spec, "--json", "--w", "2", "--xlim", "40").stdout)
    assert doc["w_inf"] == pytest.approx(2.0)
    assert doc["watch"]["limit"] == pytest.approx(40.0)


# ------------------------------------------------------------------------------ exit codes
@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("w", ["0.5", "40"])
def test_exit_code_agrees_with_status(method, w, cli, case):
    result = cli("certify", case, "--json", "--w", w, "--method", method)
    assert result.exit_code in (0, 1), result.stderr
    doc = strict_json(result.stdout)
    assert doc["schema"] == "nncert/certify/v1"
    assert doc["status"] in EXIT_CODE
    if result.exit_code == 0:
        assert doc["status"] == "certified"
    elif doc["status"] != "certified":
        assert EXIT_CODE[doc["status"]] == 1
    else:  # a certified status from an unsound (sampled) method must not exit 0
        assert method == "lemma1-sampled", doc
    assert result.stderr == ""  # --json: nothing else anywhere


def test_small_attack_certifies_and_large_does_not(cli, case):
    """The shared fixture sits where the cross-checks need it: certified at w = 1, not at w = 40."""
    small = strict_json(cli("certify", case, "--json", "--w", "1").stdout)
    large = strict_json(cli("certify", case, "--json", "--w", "40").stdout)
    assert small["status"] == "certified"
    assert large["status"] == "not_certified" and "x[2]" in large["reason"]


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("w", ["0", "1", "100"])
def test_unstabilisable_loop_is_never_certified(method, w, cli, make_case, tmp_path):
    """A zero network on the unstable cart-pole: A + B K C = A has rho > 1, so there is no
    certificate, whatever the attack level or limit."""
    spec = make_case(tmp_path, state_dict=zero_policy())
    result = cli("certify", spec, "--json", "--w", w, "--xlim", "1e9", "--method", method)
    assert result.exit_code == 1, result.stderr
    doc = strict_json(result.stdout)
    assert doc["status"] == "inconclusive", doc
    assert doc["reason"].startswith("no stabilising K")
    assert doc["rho"] is None or doc["rho"] >= 1.0


def test_unstabilisable_loop_table_says_why(cli, make_case, tmp_path):
    spec = make_case(tmp_path, state_dict=zero_policy())
    result = cli("certify", spec)
    assert result.exit_code == 1
    assert result.stderr == ""
    assert "no stabilising K" in result.stdout and "inconclusive" in result.stdout
    header = result.stdout.splitlines()[1]
    assert "last iterate" in header and "bound" not in header


# ---------------------------------------------------------------------------- internal errors
def test_internal_error_is_one_line_exit_3(cli, case, monkeypatch):
    import nncert_cli.certificates.methods as certify_cmd  # api.certify's certifier calls prepare

    def broken(problem):
        raise ZeroDivisionError("a bug of ours")

    monkeypatch.setattr(certify_cmd, "prepare", broken)
    monkeypatch.delenv("NNCERT_DEBUG", raising=False)
    result = cli("certify", case, "--json")
    assert result.exit_code == 3
    assert result.stdout == ""
    message = result.stderr.strip()
    assert "\n" not in message and "Traceback" not in message
    assert message.startswith("Error: internal error (ZeroDivisionError: a bug of ours)")
    assert "NNCERT_DEBUG" in message


def test_internal_error_with_debug_reraises(cli, case, monkeypatch):
    import nncert_cli.certificates.methods as certify_cmd  # api.certify's certifier calls prepare

    def broken(problem):
        raise ZeroDivisionError("a bug of ours")

    monkeypatch.setattr(certify_cmd, "prepare", broken)
    monkeypatch.setenv("NNCERT_DEBUG", "1")
    result = cli("certify", case)
    assert isinstance(result.exception, ZeroDivisionError)


def test_input_errors_are_not_internal_errors(cli, make_case, tmp_path):
    """An NNCertError raised deep in loading is exit 2, never 3."""
    spec = make_case(tmp_path, spec={"plant": {"B": [0.0, 0.1]}})
    assert_input_error(cli("certify", spec, "--json"), "B: expected 4x?, got 2x1")


# ------------------------------------------------------------------------------ determinism (6)
_RUN_ALL = """
import sys
from click.testing import CliRunner
from nncert_cli.cli.main import main
for method in sys.argv[2:]:
    r = CliRunner().invoke(main, ["certify", sys.argv[1], "--json", "--w", "3", "--method", method])
    sys.stdout.write(f"{method} {r.exit_code}\\n{r.stdout}")
"""


def test_certify_json_is_byte_identical_across_runs(cli, case, tmp_path):
    """Item 6: the same command gives the same bytes, in fresh processes with different hash
    seeds (so no set or dict ordering can leak into the output), and in-process too."""
    methods = sorted(METHODS)
    runs = []
    for hash_seed in ("0", "12345"):
        env = dict(os.environ, PYTHONHASHSEED=hash_seed)
        proc = subprocess.run(
            [sys.executable, "-c", _RUN_ALL, str(case), *methods],
            capture_output=True,
            env=env,
            cwd=tmp_path,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr.decode()
        runs.append(proc.stdout)
    assert runs[0] == runs[1]
    in_process = "".join(
        f"{m} {r.exit_code}\n{r.stdout}"
        for m in methods
        for r in [cli("certify", case, "--json", "--w", "3", "--method", m)]
    ).encode()
    assert in_process == runs[0]
    for m in methods:
        assert f"{m} 0\n".encode() in runs[0] or f"{m} 1\n".encode() in runs[0]


def test_installed_command_json_is_byte_identical(case, tmp_path):
    """`nncert certify --json` through the real entry point, twice."""
    outs = [
        subprocess.run(
            [sys.executable, "-m", "nncert_cli", "certify", str(case), "--json"],
            capture_output=True,
            cwd=tmp_path,
            timeout=120,
        )
        for _ in range(2)
    ]
    assert [p.returncode for p in outs] == [0, 0], outs[0].stderr.decode()
    assert outs[0].stdout == outs[1].stdout
    assert outs[0].stderr == b""
    strict_json(outs[0].stdout.decode())
