"""The error boundary (ecot_jax.cli): user errors print one `error:` paragraph and exit 2, bugs keep
their traceback, `--debug` / ECOT_DEBUG=1 show it; the real entry points run as subprocesses on
inputs that fail before JAX compiles anything."""

import os
import subprocess
import sys

import pytest

from ecot_jax import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _entry(*args, env=None, timeout=300):
    base = {k: v for k, v in os.environ.items() if k != cli.DEBUG_ENV}
    env = dict(base, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu", **(env or {}))
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def test_user_error_is_one_paragraph_with_exit_code_2(capsys, monkeypatch):
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)

    def main(argv):
        raise cli.UserError("config.data.max_tokens=8 is too small\nraise it to 256")

    assert cli.run(main, prog="demo", argv=["demo"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("demo: error: config.data.max_tokens=8 is too small\n  raise it to 256\n")
    assert "Traceback" not in err and "--debug" in err
    assert cli.run(main, prog="demo", argv=["demo", "--debug"]) == 2
    assert "Traceback" in capsys.readouterr().err
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    assert cli.run(main, prog="demo", argv=["demo"]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_only_our_own_checks_are_classified_as_user_errors(monkeypatch, capsys):
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    from ecot_jax.checkpoints import load_checkpoint

    assert cli.run(lambda argv: load_checkpoint("/no/such/checkpoint"), prog="demo", argv=["demo"]) == 2
    assert "demo: error: checkpoint directory /no/such/checkpoint does not exist" in capsys.readouterr().err
    with pytest.raises(ValueError):  # raised inside a library, not by our checks: a bug, traceback kept
        cli.run(lambda argv: int("not a number"), prog="demo", argv=["demo"])
    with pytest.raises(ZeroDivisionError):
        cli.run(lambda argv: 1 / 0, prog="demo", argv=["demo"])
    assert cli.run(lambda argv: (_ for _ in ()).throw(cli.Preempted("pre-empted at step 3; re-run to resume")),
                   prog="demo", argv=["demo"]) == cli.EXIT_PREEMPTED
    assert "pre-empted at step 3; re-run to resume" in capsys.readouterr().err
    assert cli.run(lambda argv: None, prog="demo", argv=["demo"]) == 0


def test_hf_and_synthetic_entry_points_use_the_boundary(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    from ecot_jax.data.synthetic.__main__ import main as synthetic_main
    from ecot_jax.hf import main as hf_main

    code = cli.run(lambda argv: hf_main(argv[1:]), prog="python -m ecot_jax.hf",
                   argv=["hf", "export", "--checkpoint", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert code == 2 and f"--checkpoint {tmp_path / 'missing'} is not a directory" in capsys.readouterr().err
    (tmp_path / "world").write_text("a file where the world should go")
    code = cli.run(lambda argv: synthetic_main(argv[1:]), prog="python -m ecot_jax.data.synthetic",
                   argv=["synthetic", "--out", str(tmp_path / "world"), "--episodes", "1"])
    err = capsys.readouterr().err
    assert code == 2 and "is not a synthetic world" in err and "Traceback" not in err, err


def test_train_py_unknown_key_is_one_error_listing_near_matches():
    run = _entry("train.py", "--config=configs/finetune_oxe.py:tiny", "--workdir=/tmp/never-made",
                 "--config.data.max_token=8")
    assert run.returncode == 2, run.stderr[-3000:]
    assert "train.py: error: unknown config key --config.data.max_token" in run.stderr
    assert "did you mean --config.data.max_tokens?" in run.stderr and "Traceback" not in run.stderr
    assert not os.path.exists("/tmp/never-made")


def test_eval_py_on_a_missing_checkpoint_with_ecot_debug_shows_the_traceback(tmp_path):
    run = _entry("eval.py", f"--checkpoint={tmp_path / 'nope'}", f"--out={tmp_path / 'out'}", env={cli.DEBUG_ENV: "1"})
    assert run.returncode == 2, run.stderr[-3000:]
    assert f"eval.py: error: checkpoint directory {tmp_path / 'nope'} does not exist" in run.stderr
    assert "Traceback" in run.stderr
