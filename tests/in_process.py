"""Command lines run in the test's process: `python -m experiments.<module> ARGS...`'s main on
the same flags, parsed from their defaults, without a new process's imports (about 3 CPU s each:
jax). Tests that assert what only a process shows (--help, the program's one-line error, a
signal, several devices, jobs it forks) start one instead."""
import contextlib
import importlib
import io
import os
import subprocess
import sys
from unittest import mock

from absl import flags

from experiments.campaign import cli

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(module: str, *args) -> int:
  """experiments.<module>'s main on the process's FLAGS parsed from `args` (tests/conftest.py
  forgets that module's flags after the test) -> its exit status: 0, or sys.exit's code. What
  main raises otherwise (app.UsageError) reaches the caller."""
  program = importlib.import_module(f"experiments.{module}")
  flags.FLAGS.unparse_flags()
  argv = flags.FLAGS([module, *args])  # [module, the arguments that are no flags (a command)]
  try:
    program.main(argv)
  except SystemExit as e:
    return 0 if e.code is None else e.code
  finally:
    flags.FLAGS.unparse_flags()
  return 0


def campaign(*args, env=None) -> subprocess.CompletedProcess:
  """The command's exit status, stdout and stderr as subprocess.run(capture_output=True,
  text=True) gives them, run from the repository root with `env`'s variables set (the jobs it
  starts inherit them). The flags live on a FlagValues of the call's own (the process's FLAGS
  may hold experiments.report's --campaign and --out)."""
  own = flags.FlagValues()
  cli.define_flags(own)
  argv = ["campaign", *args]
  stdout, stderr = io.StringIO(), io.StringIO()
  with (mock.patch.object(cli, "FLAGS", own), mock.patch.dict(os.environ, env or {}),
        mock.patch.object(sys, "argv", argv), contextlib.chdir(REPO),
        contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr)):
    try:
      cli.main(own(argv))
      rc = 0
    except SystemExit as e:
      rc = 0 if e.code is None else e.code
  return subprocess.CompletedProcess(argv, rc, stdout.getvalue(), stderr.getvalue())
