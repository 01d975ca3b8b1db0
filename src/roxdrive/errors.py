"""Errors a person can read: the command-line tools print a project error as ``error: <message>`` and exit 2.

The project's validation raises ``ValueError`` subclasses (``CheckpointError``, ``VocabularyError``,
``SceneError``, ``NuScenesError`` or a plain ``ValueError`` naming the bad setting). When such an error is the
cause of a failure, often wrapped by jsonargparse or Lightning, ``train.py`` and the ``python -m roxdrive.*``
tools print its message and the argument it names instead of the chained traceback; ``--debug`` or
``ROXDRIVE_DEBUG=1`` shows the traceback.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import traceback
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

#: environment variable that makes every tool show the full traceback (as ``--debug`` does).
DEBUG_ENV = "ROXDRIVE_DEBUG"
#: top-level packages whose ``ValueError`` is a project error (a checked rule with a message for a person).
PROJECT_PACKAGES = ("roxdrive", "datamodules", "callbacks")
#: exit status of a run refused for a bad argument or input (argparse's status for a usage error).
EXIT_USAGE = 2


def exception_chain(err: BaseException) -> list[BaseException]:
    """``err`` and the exceptions behind it, outermost first: ``__cause__``, else ``__context__`` unless suppressed."""
    chain: list[BaseException] = []
    current: BaseException | None = err
    while current is not None and all(current is not seen for seen in chain):
        chain.append(current)
        current = current.__cause__ or (None if current.__suppress_context__ else current.__context__)
    return chain


def raised_in_project(err: BaseException) -> bool:
    """Whether the innermost frame of ``err``'s traceback is in one of ``PROJECT_PACKAGES``."""
    frames = list(traceback.walk_tb(err.__traceback__))
    if not frames:
        return False
    namespace = frames[-1][0].f_globals
    spec = namespace.get("__spec__")  # ``python -m roxdrive.x`` runs as ``__main__``; its spec keeps the name
    module = str(spec.name if spec is not None else namespace.get("__name__", ""))
    return module.split(".")[0] in PROJECT_PACKAGES


def project_error(err: BaseException) -> ValueError | None:
    """The innermost ``ValueError`` of ``err``'s chain raised by project code, or None (a bug: show the traceback)."""
    found = [e for e in exception_chain(err) if isinstance(e, ValueError) and raised_in_project(e)]
    return found[-1] if found else None


def blame(message: str, options: Mapping[str, object]) -> str | None:
    """The option (``--flag value``) that ``message`` names, or None.

    ``options`` maps each option's flag (``--data.init_args.batch_size``, or a positional's name) to its value.
    An option is named when the message holds ``<last part of the flag>=<value>`` as a word (``batch_size=-3``);
    failing that, the option whose string value (3 characters or more) the message quotes first (longest on a tie).
    """
    quoted = []
    for flag, value in options.items():
        name = flag.lstrip("-").rsplit(".", 1)[-1].replace("-", "_")
        if value is not None and re.search(rf"(?<![\w.]){re.escape(f'{name}={value}')}(?![\w.])", message):
            return _spell(flag, value)
        if isinstance(value, str) and len(value) >= 3 and value in message:
            quoted.append((message.index(value), -len(value), flag, value))
    if not quoted:
        return None
    *_, flag, value = min(quoted)
    return _spell(flag, value)


def _spell(flag: str, value: object) -> str:
    return f"{flag} {value}" if flag.startswith("-") else f"{flag}={value}"


def argparse_options(args: argparse.Namespace, positional: tuple[str, ...] = ()) -> dict[str, object]:
    """``blame``'s options from parsed argparse ``args``: ``--flag-name`` per option, the name per positional."""
    skip = {"fn", "cmd", "command", "debug"}
    return {(k if k in positional else "--" + k.replace("_", "-")): v for k, v in vars(args).items() if k not in skip}


def debug_requested(argv: list[str]) -> tuple[bool, list[str]]:
    """``(debug, argv without --debug)``: debug is on with ``--debug`` or ``ROXDRIVE_DEBUG`` set to a non-empty, non-0 value."""
    env = os.environ.get(DEBUG_ENV, "")
    return "--debug" in argv or env not in ("", "0"), [a for a in argv if a != "--debug"]


def report(err: ValueError, argument: str | None) -> str:
    """The lines printed for a project error: ``error: <message>``, the argument it names, how to see more."""
    lines = [f"error: {err}"]
    if argument is not None:
        lines.append(f"  argument: {argument}")
    lines.append(f"  (--debug or {DEBUG_ENV}=1 shows the traceback)")
    return "\n".join(lines)


@contextmanager
def readable_errors(debug: bool, options: Mapping[str, object] | None = None) -> Iterator[None]:
    """Turn a project error raised inside the block into ``report`` on stderr and ``SystemExit(EXIT_USAGE)``.

    Any other exception, and every exception when ``debug`` is true, propagates with its traceback.
    """
    try:
        yield
    except Exception as err:
        root = None if debug else project_error(err)
        if root is None:
            raise
        print(report(root, blame(str(root), options or {})), file=sys.stderr)
        raise SystemExit(EXIT_USAGE) from None
