"""What every command of the command line shares: its parser's layout (one help line, a
description, examples), the exit codes, the messages of bad input, progress bars on stderr, the
reading of logs and maps, and the client of a running service (``--url``, ``PROGVALVE_URL``).

Exit codes: 0 done, 2 bad input (the message names the file, line and column, or the field), 1
failed (a run that did not finish, a service that cannot be reached or answered 5xx).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import shutil
import sys
import textwrap
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from progvalve.errors import ConfigError, CsvFileError, ProgvalveError
from progvalve.jsonsafe import finite

if TYPE_CHECKING:
    from progvalve.client import Client
    from progvalve.flowmap import FlowMap
    from progvalve.measured_log import MeasuredLog

URL_ENV = "PROGVALVE_URL"
"""Environment variable naming the service the commands talk to when ``--url`` is not given."""

EXIT_DONE, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


class CommandError(Exception):
    """Ends a command with ``message`` on stderr and exit ``code``."""

    def __init__(self, message: str, code: int = EXIT_BAD_INPUT) -> None:
        self.message = message
        self.code = code
        super().__init__(message)


def bad_input(message: str) -> CommandError:
    return CommandError(message, EXIT_BAD_INPUT)


def failed(message: str) -> CommandError:
    return CommandError(message, EXIT_FAILED)


# -- parsers --------------------------------------------------------------------------------


def add_command(
    sub: Any,
    name: str,
    *,
    help: str,
    description: str,
    examples: Sequence[str],
    remote: bool = True,
) -> argparse.ArgumentParser:
    """A subcommand with a one-line ``help`` (the line of ``progvalve --help``), a
    ``description`` (wrapped), ``examples`` (shell lines, each with its ``#`` comment) and,
    with ``remote``, the options ``--url`` and ``--quiet``."""
    epilog = "examples:\n" + "\n".join(f"  {line}" for line in examples)
    p: argparse.ArgumentParser = sub.add_parser(
        name,
        help=help,
        description=textwrap.fill(description, 88),
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "-q", "--quiet", action="store_true", help="no progress bars and no summary on stderr"
    )
    if remote:
        p.add_argument(
            "--url",
            default=None,
            help=f"work through the service at this address (default ${URL_ENV}; unset: here)",
        )
    return p


def run_command(func: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """``func(args)`` with the project's exit codes: errors of the input (a library error, a
    file that cannot be read, a service's 4xx) give 2, a failure 1, each with its message."""
    from progvalve.client import ApiError

    try:
        return func(args)
    except CommandError as exc:
        print(f"error: {exc.message}", file=sys.stderr)
        return exc.code
    except ProgvalveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ApiError as exc:
        print(
            f"error: the service answered {exc.status_code}: {api_detail(exc.detail)}",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT if 400 <= exc.status_code < 500 else EXIT_FAILED
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return EXIT_FAILED
    except Exception as exc:
        if _is_transport_error(exc):
            print(f"error: cannot reach the service: {exc}", file=sys.stderr)
            return EXIT_FAILED
        raise


def _is_transport_error(exc: BaseException) -> bool:
    try:
        import httpx
    except ImportError:
        return False
    return isinstance(exc, httpx.TransportError)


def api_detail(detail: Any) -> str:
    """A service's ``detail`` as one line per problem: the field or the line and column, then
    the message."""
    if isinstance(detail, list):
        parts = []
        for item in detail:
            if not isinstance(item, dict):
                parts.append(str(item))
                continue
            msg = str(item.get("msg", item))
            loc = [str(x) for x in item.get("loc", []) if x not in ("body", "query", "form")]
            if loc and not msg.startswith("line "):
                msg = f"{'.'.join(loc)}: {msg}"
            parts.append(msg)
        return "; ".join(parts)
    return str(detail)


# -- output ---------------------------------------------------------------------------------


def note(args: argparse.Namespace, text: str) -> None:
    """A line for people on stderr (none with ``--quiet``)."""
    if not getattr(args, "quiet", False):
        print(text, file=sys.stderr)


def out_dir(path: str | os.PathLike[str]) -> Path:
    """The output directory, made if needed (2 when it cannot be)."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise bad_input(f"cannot make the output directory {p}: {exc}") from None
    return p


def write_text(path: Path, text: str | bytes) -> Path:
    try:
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise bad_input(f"cannot write {path}: {exc}") from None
    return path


def write_json(path: Path, value: Any) -> Path:
    """``value`` as strict JSON: a NaN or an infinity (an unbounded standard error, say) is
    written as null, as the service's responses send it."""
    return write_text(path, json.dumps(finite(value), indent=2, allow_nan=False) + "\n")


@contextlib.contextmanager
def progress(
    args: argparse.Namespace, total: float | None, desc: str, unit: str = "it"
) -> Iterator[Any]:
    """A progress bar on stderr, silent with ``--quiet`` or when stderr is not a terminal."""
    from tqdm import tqdm

    quiet = getattr(args, "quiet", False) or not sys.stderr.isatty()
    size = shutil.get_terminal_size((80, 24))  # a terminal of unknown size: 80 × 24
    bar = tqdm(
        total=total,
        desc=desc,
        unit=unit,
        file=sys.stderr,
        disable=quiet,
        leave=False,
        ncols=min(size.columns or 80, 120),
        nrows=size.lines or 24,
    )
    try:
        yield bar
    finally:
        bar.close()


# -- inputs ---------------------------------------------------------------------------------


def read_bytes(path: str | os.PathLike[str], what: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise bad_input(f"cannot read the {what} {path}: {exc.strerror or exc}") from None


def read_json(path: str | os.PathLike[str], what: str) -> Any:
    """A JSON file (``-`` for stdin); a syntax error names the line and column."""
    try:
        text = sys.stdin.read() if str(path) == "-" else Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise bad_input(f"cannot read the {what} {path}: {exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise bad_input(f"{path}: line {exc.lineno}, column {exc.colno}: {exc.msg}") from None


def in_file(path: str | os.PathLike[str], exc: ProgvalveError) -> CommandError:
    """A library's refusal of a file, named after the file."""
    return bad_input(f"{path}: {exc}")


def read_flowmap(path: str | None, max_current_ma: float | None) -> tuple[FlowMap, bytes | None]:
    """The catalogue map of ``path`` and its bytes, or the shipped default map and None."""
    from progvalve.flowmap import load_default_flowmap, parse_flowmap_csv

    if path is None:
        return load_default_flowmap(), None
    data = read_bytes(path, "flow map")
    try:
        fm = parse_flowmap_csv(data, name=Path(path).stem, max_current_ma=max_current_ma)
    except ProgvalveError as exc:
        raise in_file(path, exc) from None
    return fm, data


def flowmap_sha256(data: bytes | None) -> str:
    """SHA-256 of a map's file, or of the shipped default map's (as the service names it)."""
    from progvalve.flowmap import default_flowmap_sha256

    return default_flowmap_sha256() if data is None else hashlib.sha256(data).hexdigest()


def read_channels(path: str | None) -> dict[str, str] | None:
    """The ``--channels`` map: a JSON object of project names → the log's own names."""
    if path is None:
        return None
    value = read_json(path, "channel map")
    if not isinstance(value, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in value.items()
    ):
        raise bad_input(
            f"{path}: must be a JSON object of names, e.g. "
            '{"t_s": "Zeit", "p1_bar": "rig/P_head"}'
        )
    return value


def read_log(
    path: str, max_current_ma: float | None, channels: Mapping[str, str] | None
) -> MeasuredLog:
    """A measured log in any format (:func:`progvalve.measured_log.read_measured_log`); a
    refusal names the file, then the line and column or the channel."""
    from progvalve.measured_log import read_measured_log

    p = Path(path)
    if not p.is_file():
        raise bad_input(f"cannot read the log {path}: no such file")
    try:
        return read_measured_log(p, max_current_ma=max_current_ma, channels=channels)
    except CsvFileError as exc:
        raise in_file(path, exc) from None
    except ConfigError as exc:
        raise in_file(path, exc) from None
    except OSError as exc:
        raise bad_input(f"cannot read the log {path}: {exc}") from None


# -- the service ------------------------------------------------------------------------------


def service_url(args: argparse.Namespace) -> str | None:
    url = getattr(args, "url", None) or os.environ.get(URL_ENV) or None
    return url.strip() if url else None


def connect(url: str) -> Client:
    try:
        from progvalve.client import Client
    except ImportError as exc:  # pragma: no cover - httpx is a dependency of the client
        raise failed(f"talking to a service needs httpx ({exc})") from None
    try:
        return Client(url, timeout_s=120.0)
    except ImportError as exc:
        raise failed(
            f"talking to a service needs httpx ({exc.name} is missing); "
            "install it with: pip install 'progvalve[server]'"
        ) from None


def upload_flowmap(c: Client, path: str, max_current_ma: float | None) -> str:
    """The id of the service's copy of a map file (uploaded, or the one already stored)."""
    from progvalve.client import ApiError

    try:
        return str(
            c.upload_flowmap(path, name=Path(path).stem, max_current_ma=max_current_ma)["id"]
        )
    except ApiError as exc:
        if exc.existing_id is not None:
            return exc.existing_id
        raise
    except OSError as exc:
        raise bad_input(f"cannot read the flow map {path}: {exc}") from None


def upload_log(
    c: Client,
    path: str,
    *,
    max_current_ma: float | None,
    flowmap_id: str | None,
    channels: Mapping[str, str] | None,
) -> str:
    """The id of the service's copy of a log file (uploaded, or the one already stored: it
    is the same file, read the same way). A refusal names the file."""
    from progvalve.client import ApiError

    try:
        rec = c.upload_measurement(
            path,
            name=Path(path).name,
            max_current_ma=max_current_ma,
            flowmap_id=flowmap_id,
            channels=channels,
        )
    except ApiError as exc:
        if exc.existing_id is not None:
            return exc.existing_id
        if 400 <= exc.status_code < 500:
            raise bad_input(f"{path}: {api_detail(exc.detail)}") from None
        raise
    except OSError as exc:
        raise bad_input(f"cannot read the log {path}: {exc}") from None
    return str(rec["id"])


def wait_job(
    args: argparse.Namespace, c: Client, kind: str, job_id: str, desc: str
) -> dict[str, Any]:
    """Wait for a service's calibration or tuning with a progress bar; 1 unless it is done."""
    with progress(args, None, desc) as bar:

        def show(rec: dict[str, Any]) -> None:
            p = rec.get("progress") or {}
            if "evaluation" in p and p.get("n"):
                bar.total = p["n"]
                bar.n = p["evaluation"]
            bar.set_postfix_str(rec["status"], refresh=True)

        rec = c.wait_job(kind, job_id, on_poll=show)
    if rec["status"] != "done":
        raise failed(f"{kind[:-1]} {job_id} {rec['status']}: {rec.get('error')}")
    return rec
