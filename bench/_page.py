"""The benchmarks page: each bench script's ``--write-docs`` replaces its own section of
``docs/benchmarks.md``, the text between ``<!-- bench:NAME -->`` and ``<!-- /bench:NAME -->``
(NAME is the script's name, or ``script:label`` for one of several runs of a script), and
leaves every other byte of the page as it was.

A section starts with `header`: the command as typed, the date (UTC) and the machine. Not a
benchmark itself; imported by the scripts in this directory (``import _page``).
"""

from __future__ import annotations

import datetime
import os
import platform
import re
import shlex
import sys
from pathlib import Path

PAGE = Path(
    os.environ.get("ROLLSERVO_BENCH_PAGE")
    or Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"
)
"""The page the scripts write (``ROLLSERVO_BENCH_PAGE`` overrides it, e.g. to try a script
without touching the real page)."""
MARKER = re.compile(r"<!-- (/?)bench:([A-Za-z0-9_.:-]+) -->")
ENV_SHOWN = ("FASTDDS_BUILTIN_TRANSPORTS", "RMW_IMPLEMENTATION")
"""Environment variables that change a measurement: shown before the command when set."""


class PageError(ValueError):
    """The page's markers are not balanced (the message names the file and the marker)."""


def add_flag(parser) -> None:
    """``--write-docs [LABEL]`` on a script's argument parser."""
    parser.add_argument(
        "--write-docs",
        nargs="?",
        const="",
        default=None,
        metavar="LABEL",
        help="after printing, write the figures into this script's section of "
        "docs/benchmarks.md (with LABEL: the section script:LABEL, one of several runs)",
    )


def section_name(script_file: str, label: str) -> str:
    """The section of a script (its ``__file__``) and an optional ``--write-docs`` label."""
    name = Path(script_file).stem
    return f"{name}:{label}" if label else name


def sections(text: str, path: str | Path = PAGE) -> dict[str, tuple[int, int]]:
    """Each section's (start, end) in `text`: from the end of its opening marker to the
    start of its closing marker. Raises `PageError` on a marker that is unclosed, closed
    without being opened, nested in another section or used twice."""
    found: dict[str, tuple[int, int]] = {}
    open_name, open_end = None, 0
    for m in MARKER.finditer(text):
        closing, name = m.group(1) == "/", m.group(2)
        line = text.count("\n", 0, m.start()) + 1
        if not closing:
            if open_name is not None:
                raise PageError(
                    f"{path}:{line}: <!-- bench:{name} --> opens inside the "
                    f"section <!-- bench:{open_name} --> (no closing marker)"
                )
            if name in found:
                raise PageError(f"{path}:{line}: <!-- bench:{name} --> appears twice")
            open_name, open_end = name, m.end()
        elif name != open_name:
            raise PageError(
                f"{path}:{line}: <!-- /bench:{name} --> closes a section that "
                f"is not open" + (f" (open: <!-- bench:{open_name} -->)" if open_name else "")
            )
        else:
            found[name] = (open_end, m.start())
            open_name = None
    if open_name is not None:
        raise PageError(
            f"{path}: <!-- bench:{open_name} --> is never closed "
            f"(<!-- /bench:{open_name} --> missing)"
        )
    return found


def replace_section(
    text: str, name: str, body: str, path: str | Path = PAGE, title: str | None = None
) -> str:
    """`text` with section `name` holding `body`; a missing section is added at the end
    (under ``## title`` if given). Everything outside the section is kept byte for byte."""
    if not MARKER.fullmatch(f"<!-- bench:{name} -->"):
        raise PageError(f"{path}: {name!r} is not a section name (letters, digits, _.:-)")
    body = "\n" + body.strip("\n") + "\n"
    spans = sections(text, path)
    if name in spans:
        start, end = spans[name]
        return text[:start] + body + text[end:]
    head = f"## {title}\n\n" if title else ""
    sep = "" if not text else "\n" if text.endswith("\n") else "\n\n"
    return f"{text}{sep}{head}<!-- bench:{name} -->{body}<!-- /bench:{name} -->\n"


def write_section(name: str, body: str, path: str | Path = PAGE, title: str | None = None) -> None:
    """Replace (or add) section `name` of the page at `path`."""
    path = Path(path)
    text = path.read_text() if path.exists() else ""
    path.write_text(replace_section(text, name, body, path, title))
    print(f"wrote <!-- bench:{name} --> in {path}")


def steal_s() -> float | None:
    """CPU time the hypervisor gave to other guests so far (all CPUs, /proc/stat), s."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def steal_since(start: float | None) -> float | None:
    """Steal since `start` (a `steal_s` reading), s; None where /proc/stat has none."""
    now = steal_s()
    return None if start is None or now is None else now - start


def machine() -> str:
    """CPU model and count, kernel, Python and rclpy versions of this machine."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        info = ""
    models = re.findall(r"^model name\s*:\s*(.+)$", info, re.M)
    count = len(re.findall(r"^processor\s*:", info, re.M)) or os.cpu_count()
    parts = [
        f"{models[0].strip() if models else platform.machine()} × {count} CPUs",
        f"kernel {platform.release()}",
        f"Python {platform.python_version()}",
    ]
    try:
        from importlib.metadata import PackageNotFoundError, version

        parts.append(f"rclpy {version('rclpy')}")
    except (ImportError, PackageNotFoundError):
        pass
    return ", ".join(parts)


def command(argv: list[str] | None = None) -> str:
    """The command as typed (``python`` and sys.argv), after the settings in `ENV_SHOWN`."""
    env = [f"{k}={shlex.quote(os.environ[k])} " for k in ENV_SHOWN if k in os.environ]
    return "".join(env) + shlex.join(["python", *(sys.argv if argv is None else argv)])


def header(steal: float | None = None, argv: list[str] | None = None) -> str:
    """The line a section starts with: command, date (UTC), machine, and the hypervisor's
    steal during the run if the script measured it (s)."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    line = f"`{command(argv)}`, measured {now} on {machine()}"
    if steal is not None:
        line += f"; hypervisor steal during the run {steal:.2f} s"
    return line + "."


def table(head: list[str], rows: list[list]) -> str:
    """A markdown table (``|`` in a cell is escaped)."""

    def cells(row):
        return "| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |"

    return "\n".join([cells(head), "|" + "---|" * len(head), *map(cells, rows)])
