"""The entry points' outer layer: `run(main)` is absl's ``app.run`` with a user's mistake reported as
one paragraph on stderr (exit 1, no traceback; ``--verbosity=1`` shows it) and Ctrl-C as one short
message (where it stopped, what is kept, how to resume; exit 130).
"""

from __future__ import annotations

import contextlib
import functools
import os
import shlex
import signal
import sys
import threading
from typing import Callable

from absl import app

# What a user's input can cause (a bad value, a missing file, a diverged run): the message is the
# report. Anything else is a bug and keeps its traceback.
USER_ERRORS = (
  app.UsageError,
  ValueError,
  FileNotFoundError,
  FileExistsError,
  NotADirectoryError,
  IsADirectoryError,
  PermissionError,
  FloatingPointError,
)

INTERRUPT_EXIT = 130  # 128 + SIGINT, what a shell reports for a Ctrl-C


class Interrupted(KeyboardInterrupt):
  """A Ctrl-C carrying the entry point's account of it (where it stopped, what is kept)."""

  def __init__(self, message: str):
    super().__init__(message)
    self.message = message


def module_name() -> str:
  """The running entry point's module (``experiments.pretrain``), else the script's name.

  Returns:
    The dotted module name ``python -m`` was given, or the basename of ``sys.argv[0]``.
  """
  spec = getattr(sys.modules.get("__main__"), "__spec__", None)
  if spec is not None and spec.name and spec.name != "__main__":
    return spec.name
  return os.path.basename(sys.argv[0] if sys.argv else "main")


def resume_command() -> str:
  """The command that started this process, to paste again (``python -m MODULE ARGS``).

  Returns:
    The command line.
  """
  return "python -m " + shlex.join([module_name(), *sys.argv[1:]])


def _paragraph(text: str) -> str:
  # One paragraph: a message's own line breaks stay, its blank lines go.
  return "\n".join(line for line in str(text).strip().splitlines() if line.strip())


def _verbose() -> bool:
  from absl import flags

  try:
    return bool(flags.FLAGS.is_parsed() and flags.FLAGS["verbosity"].value >= 1)
  except KeyError:
    return False


@contextlib.contextmanager
def deferred_sigint(reraise: bool = True):
  """Holds a Ctrl-C back while the block runs (a checkpoint or results write), then delivers it.

  Outside the main thread (where signal handlers cannot be set) the block runs unprotected.

  Args:
    reraise: raise ``KeyboardInterrupt`` after the block when a Ctrl-C came in during it (False:
      swallow it, for clean-up that runs because of an earlier Ctrl-C).

  Yields:
    None.
  """
  if threading.current_thread() is not threading.main_thread():
    yield
    return
  if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # e.g. a background job of a script
    yield
    return
  got = []
  previous = signal.signal(signal.SIGINT, lambda *_: got.append(True))
  try:
    yield
  finally:
    signal.signal(signal.SIGINT, previous)
  if got and reraise:
    raise KeyboardInterrupt


def ignore_sigint() -> None:
  """A worker process's initializer: Ctrl-C reaches every process of the terminal's group, and
  the parent alone reports it (no traceback per worker)."""
  signal.signal(signal.SIGINT, signal.SIG_IGN)


def _interrupted(message: str, exit_fn: Callable[[int], None]) -> None:
  signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the message
  print(_paragraph(message), file=sys.stderr)
  sys.stdout.flush()
  sys.stderr.flush()
  # Leave without the interpreter's shutdown: libraries' background threads (orbax's event loop,
  # XLA's compile pool, data workers) then print pages of errors or crash instead of a clean end.
  exit_fn(INTERRUPT_EXIT)


def wrap(
  main: Callable,
  on_interrupt: Callable[[], str] | None = None,
  exit_fn: Callable[[int], None] = os._exit,
) -> Callable:
  """``main`` with the error and interrupt reporting of `run`.

  Args:
    main: an absl main, ``main(argv)``.
    on_interrupt: returns the message for a plain Ctrl-C (an `Interrupted` brings its own);
      default: "interrupted" and the command to start again.
    exit_fn: how an interrupted run leaves (``os._exit``; tests pass ``sys.exit``).

  Returns:
    The wrapped main.
  """

  @functools.wraps(main)
  def wrapped(argv):
    prog = module_name().rsplit(".", 1)[-1]
    try:
      return main(argv)
    except Interrupted as e:
      _interrupted(e.message, exit_fn)
    except KeyboardInterrupt:
      msg = on_interrupt() if on_interrupt else f"{prog}: interrupted; run {resume_command()}"
      _interrupted(msg, exit_fn)
    except USER_ERRORS as e:
      if _verbose():
        raise
      print(f"{prog}: error: {_paragraph(e)}", file=sys.stderr)
      sys.exit(1)

  return wrapped


def run(
  main: Callable,
  on_interrupt: Callable[[], str] | None = None,
  exit_fn: Callable[[int], None] = os._exit,
) -> None:
  """``absl.app.run(main)``: a user's mistake is one paragraph (exit 1), Ctrl-C one message (130).

  Args:
    main: an absl main, ``main(argv)``.
    on_interrupt: see `wrap`.
    exit_fn: see `wrap`.
  """
  app.run(wrap(main, on_interrupt, exit_fn))
