"""The benchmarks page and the module the bench scripts write it with (``bench/_page.py``).

No ROS, nothing measured: section replacement on strings and temporary files, and the
markers of docs/benchmarks.md.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
HELPERS = {"_page", "echo_like"}
"""Files in bench/ that are not benchmarks (the page module, the echo-like reader)."""


def _load_page():
    spec = importlib.util.spec_from_file_location("_page", BENCH / "_page.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


page = _load_page()

TEXT = """# Title

Intro, kept.

<!-- bench:a -->
old a
<!-- /bench:a -->

Between a and b.

<!-- bench:b:run_1 -->
| x | y |
|---|---|
| 1 | 2 |
<!-- /bench:b:run_1 -->
Trailing text without a final newline"""


def test_replace_keeps_everything_else_byte_identical():
    new = page.replace_section(TEXT, "a", "new a\n\nsecond line")
    before, after = TEXT.split("old a\n")
    assert new == before + "new a\n\nsecond line\n" + after
    assert page.sections(new).keys() == {"a", "b:run_1"}
    b_start, b_end = page.sections(TEXT)["b:run_1"]
    nb_start, nb_end = page.sections(new)["b:run_1"]
    assert new[nb_start:] == TEXT[b_start:]  # b and everything after it, byte for byte
    assert new[nb_start:nb_end] == TEXT[b_start:b_end]
    # the same body again changes nothing
    assert page.replace_section(new, "a", "new a\n\nsecond line") == new


def test_replace_the_last_section_keeps_the_tail():
    new = page.replace_section(TEXT, "b:run_1", "\n\nonly this\n\n")
    start, end = page.sections(new)["b:run_1"]
    assert new[start:end] == "\nonly this\n"
    assert new.endswith("<!-- /bench:b:run_1 -->\nTrailing text without a final newline")
    assert new[:start] == TEXT[: page.sections(TEXT)["b:run_1"][0]]


def test_missing_section_is_created_at_the_end():
    new = page.replace_section(TEXT, "c", "figures of c")
    assert new.startswith(TEXT)
    assert new[len(TEXT) :] == "\n\n<!-- bench:c -->\nfigures of c\n<!-- /bench:c -->\n"
    titled = page.replace_section("# Page\n", "c", "x", title="Section c")
    assert titled == "# Page\n\n## Section c\n\n<!-- bench:c -->\nx\n<!-- /bench:c -->\n"
    assert page.replace_section("", "c", "x") == "<!-- bench:c -->\nx\n<!-- /bench:c -->\n"


def test_write_section_file(tmp_path):
    path = tmp_path / "benchmarks.md"
    path.write_text(TEXT)
    page.write_section("a", "written", path)
    assert path.read_text() == page.replace_section(TEXT, "a", "written")
    page.write_section("new", "added", tmp_path / "absent.md")
    assert (
        tmp_path / "absent.md"
    ).read_text() == "<!-- bench:new -->\nadded\n<!-- /bench:new -->\n"


@pytest.mark.parametrize(
    "text, marker",
    [
        ("x\n<!-- bench:a -->\nfigures\n", "<!-- bench:a -->"),  # never closed
        ("x\n<!-- /bench:a -->\n", "<!-- /bench:a -->"),  # closed, never opened
        (
            "<!-- bench:a -->\n<!-- bench:b -->\n<!-- /bench:b -->\n<!-- /bench:a -->\n",
            "<!-- bench:b -->",
        ),  # nested
        ("<!-- bench:a -->\n<!-- /bench:b -->\n", "<!-- /bench:b -->"),  # closes another
        (
            "<!-- bench:a -->\n<!-- /bench:a -->\n<!-- bench:a -->\n<!-- /bench:a -->\n",
            "<!-- bench:a -->",
        ),  # twice
    ],
)
def test_unbalanced_markers_are_an_error_naming_file_and_marker(tmp_path, text, marker):
    path = tmp_path / "benchmarks.md"
    path.write_text(text)
    with pytest.raises(page.PageError) as err:
        page.write_section("a", "body", path)
    assert str(path) in str(err.value) and marker in str(err.value)
    assert path.read_text() == text  # nothing written


def test_section_names_are_checked():
    with pytest.raises(page.PageError, match="not a section name"):
        page.replace_section(TEXT, "a b", "x")


def test_header_and_table():
    line = page.header(1.234, argv=["bench/offline_speed.py", "--sweep", "0"])
    assert line.startswith("`")
    assert "python bench/offline_speed.py --sweep 0" in line
    assert re.search(r"measured \d{4}-\d\d-\d\d \d\d:\d\d UTC on ", line)
    assert "kernel " in line and "Python " in line and "1.23 s" in line
    assert page.table(["a", "b"], [[1, "x | y"]]) == "| a | b |\n|---|---|\n| 1 | x \\| y |"
    assert page.section_name("/x/bench/soak.py", "") == "soak"
    assert page.section_name("/x/bench/soak.py", "1h") == "soak:1h"


def test_benchmarks_page_markers_are_balanced_and_name_bench_scripts():
    path = ROOT / "docs" / "benchmarks.md"
    names = page.sections(path.read_text(), path)  # raises on unbalanced markers
    scripts = {p.stem for p in BENCH.glob("*.py")} - HELPERS
    assert names
    for name in names:
        assert name.split(":")[0] in scripts, f"{path}: <!-- bench:{name} --> names no script"
    # every benchmark has a section on the page and the flag that writes it
    assert scripts <= {name.split(":")[0] for name in names}
    for script in sorted(scripts):
        assert "_page.add_flag(" in (BENCH / f"{script}.py").read_text(), script
