"""The README and the docs/ pages: every relative link and image resolves (to a file, and for ``#anchor`` links to
a heading, by GitHub's slug rules); the README holds exactly two set-up commands at their markers, and the test
one is what ``.ci/run`` extracts and runs; every test extra is pinned by the constraints file that command uses."""

from __future__ import annotations

import ast
import re
import shlex
import shutil
import subprocess
from functools import cache
from pathlib import Path
from urllib.parse import unquote

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CI_RUN = ROOT / ".ci" / "run"
MAIN_MARKER = "<!-- main-command -->"
TEST_MARKER = "<!-- test-command -->"
CONSTRAINTS = "constraints/test.txt"

_FENCE = re.compile(r"^\s*(```|~~~)")
_INLINE_CODE = re.compile(r"`+[^`]*`+")
# [text](target) and ![alt](target), with an optional "title"; text may hold one level of brackets.
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^()\s<>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_IMG_TAG = re.compile(r"<img\s[^>]*\bsrc=\"([^\"]+)\"")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)(?:\s+#+)?\s*$")
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def _prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) of every line outside fenced code blocks."""
    lines, fenced = [], False
    for number, line in enumerate(text.splitlines(), start=1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            lines.append((number, line))
    return lines


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: its text lower-cased, without punctuation but ``-`` and ``_``, spaces
    turned into hyphens (each one)."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
    text = text.replace("`", "").strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


@cache
def anchors(page: Path) -> frozenset[str]:
    """Every heading anchor of a Markdown page; a repeated slug gets ``-1``, ``-2``, ... as on GitHub."""
    seen: dict[str, int] = {}
    result = set()
    for _, line in _prose_lines(page.read_text(encoding="utf-8")):
        match = _HEADING.match(line)
        if not match:
            continue
        slug = github_slug(match.group(2))
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        result.add(slug if count == 0 else f"{slug}-{count}")
    return frozenset(result)


def link_targets(page: Path) -> list[tuple[int, str]]:
    """(line number, target) of every link and image in a page's prose (code spans and blocks excluded)."""
    targets = []
    for number, line in _prose_lines(page.read_text(encoding="utf-8")):
        prose = _INLINE_CODE.sub("", line)
        targets += [(number, m.group(1)) for m in _LINK.finditer(prose)]
        targets += [(number, m.group(1)) for m in _IMG_TAG.finditer(prose)]
    return targets


def broken_links(page: Path, root: Path) -> list[str]:
    """One line per relative link or image of ``page`` that does not resolve inside ``root``."""
    problems = []
    for number, target in link_targets(page):
        if _SCHEME.match(target):  # https:, mailto:: not checked (no network in tests)
            continue
        path_part, _, anchor = target.partition("#")
        where = f"{page.relative_to(root)}:{number}: {target}"
        destination = (page.parent / unquote(path_part)).resolve() if path_part else page
        if not destination.is_relative_to(root):
            problems.append(f"{where}: points outside the repository")
        elif not destination.exists():
            problems.append(f"{where}: no such file")
        elif anchor and destination.suffix != ".md":
            problems.append(f"{where}: an anchor into a file that is not Markdown")
        elif anchor and anchor not in anchors(destination):
            problems.append(f"{where}: no heading with that anchor in {destination.relative_to(root)}")
    return problems


def marked_command(readme_text: str, marker: str) -> str:
    """The command in the one-line fenced block right after ``marker`` (marker, fence, command, fence)."""
    lines = readme_text.splitlines()
    at = [i for i, line in enumerate(lines) if line.strip() == marker]
    assert len(at) == 1, f"README.md has {len(at)} lines {marker!r}; expected exactly one"
    block = lines[at[0] + 1 : at[0] + 4]
    assert len(block) == 3 and block[0] == "```" and block[2] == "```", (
        f"after {marker!r} README.md must have an opening fence, one command line and a closing fence; "
        f"it has {block!r}"
    )
    return block[1]


def setup_extras(setup_py: Path, name: str = "test") -> list[Requirement]:
    """The extra ``name`` of ``setup.py``, read from its source (the file is not run)."""
    for node in ast.walk(ast.parse(setup_py.read_text(encoding="utf-8"))):
        if isinstance(node, ast.keyword) and node.arg == "extras_require":
            return [Requirement(spec) for spec in ast.literal_eval(node.value)[name]]
    raise AssertionError(f"{setup_py} has no extras_require")


def unpinned(extras: list[Requirement], constraints_text: str) -> list[str]:
    """One line per extra that the constraints do not pin with ``==`` to a version the extra accepts."""
    pins: dict[str, str] = {}
    for line in constraints_text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        requirement = Requirement(line)
        exact = [s.version for s in requirement.specifier if s.operator == "=="]
        if len(exact) == 1 and len(requirement.specifier) == 1:
            pins[canonicalize_name(requirement.name)] = exact[0]
    problems = []
    for extra in extras:
        version = pins.get(canonicalize_name(extra.name))
        if version is None:
            problems.append(f"{extra.name}: not pinned with == ({extra})")
        elif not extra.specifier.contains(version, prereleases=True):
            problems.append(f"{extra.name}: pinned to {version}, outside the extra's {extra.specifier}")
    return problems


def _pip_install_args(command: str, extra: str) -> list[str]:
    """The words of the ``pip install`` in ``command`` that installs ``extra`` (e.g. ``.[test]``)."""
    for part in command.split("&&"):
        words = shlex.split(part)
        if words[:2] == ["pip", "install"] and extra in words:
            return words
    raise AssertionError(f"no `pip install ... {extra}` in {command!r}")


def _constraint_files(words: list[str]) -> list[str]:
    files = [words[i + 1] for i, w in enumerate(words[:-1]) if w in ("-c", "--constraint")]
    return files + [w.split("=", 1)[1] for w in words if w.startswith("--constraint=")]


# ------------------------------------------------------------------------------------------------ links


@pytest.mark.parametrize(
    "page", [README, *sorted((ROOT / "docs").glob("*.md"))], ids=lambda p: str(p.relative_to(ROOT))
)
def test_every_relative_link_resolves(page):
    problems = broken_links(page, ROOT)
    assert not problems, "broken links:\n" + "\n".join(problems)


@pytest.mark.parametrize(
    "heading, slug",
    [
        ("The op: `detr3d_ops.feature_sampling`", "the-op-detr3d_opsfeature_sampling"),
        ("Proposal queries (8- and 20-minute A/B)", "proposal-queries-8--and-20-minute-ab"),
        (
            "Performance (`python benchmarks/bench_sampling.py`)",
            "performance-python-benchmarksbench_samplingpy",
        ),
        (
            "Drop-in for Sparse4D: `detr3d_ops.deformable_aggregation`",
            "drop-in-for-sparse4d-detr3d_opsdeformable_aggregation",
        ),
        ("See [the docs](docs/a.md) now", "see-the-docs-now"),
    ],
)
def test_github_slug(heading, slug):
    assert github_slug(heading) == slug


def test_the_link_check_finds_broken_links(tmp_path):
    """Every kind of broken link is reported and nothing else: a missing file, a missing image, an anchor without
    its heading (also within the page), a link out of the tree, a link whose text is code; links inside code,
    URLs and good anchors are not."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "other.md").write_text("# Other page\n\n## Setup\n\n## Setup\n", encoding="utf-8")
    (tmp_path / "picture.png").write_bytes(b"")
    page = tmp_path / "README.md"
    page.write_text(
        "# Title\n\n"
        "[ok](docs/other.md) [ok](docs/other.md#setup-1) [ok](#title) ![ok](picture.png) [ok](https://x.org/y)\n"
        "[missing](docs/gone.md)\n"
        "![missing](images/gone.png)\n"
        "[bad anchor](docs/other.md#setup-2)\n"
        "[bad local anchor](#nothing)\n"
        "[outside](../elsewhere.md)\n"
        "[`code as text`](docs/gone.md#x)\n"
        "`[in code](nowhere.md)`\n"
        "```\n[in a block](nowhere.md)\n```\n",
        encoding="utf-8",
    )
    problems = broken_links(page, tmp_path)
    assert [p.split(": ")[0] for p in problems] == [f"README.md:{n}" for n in (4, 5, 6, 7, 8, 9)], problems
    assert "no such file" in problems[0] and "no such file" in problems[1] and "no such file" in problems[5]
    assert "no heading" in problems[2] and "no heading" in problems[3]
    assert "outside the repository" in problems[4]


# ----------------------------------------------------------------------------------------- the commands


def test_readme_has_exactly_the_two_setup_commands():
    text = README.read_text(encoding="utf-8")
    main = marked_command(text, MAIN_MARKER)
    test = marked_command(text, TEST_MARKER)
    setup_lines = [line for line in text.splitlines() if "-m venv" in line]
    assert setup_lines == [main, test], (
        f"README.md's set-up commands are {setup_lines!r}; expected the two marked"
    )
    assert main.endswith("&& detr3d demo") and "-e" in _pip_install_args(main, "."), main
    assert test.endswith('&& python -m pytest -q -m "not slow"'), test
    assert _pip_install_args(test, ".[test]")


def test_ci_runs_the_readme_test_command():
    """``.ci/run``'s own sed expression, run on the README, yields the marked test command, and CI runs it."""
    script = CI_RUN.read_text(encoding="utf-8")
    expressions = re.findall(r"sed -n '([^']+)' README\.md", script)
    assert len(expressions) == 1, (
        f".ci/run reads README.md with {len(expressions)} sed expressions; expected one"
    )
    if shutil.which("sed") is None:
        pytest.skip("no sed on this machine to run .ci/run's extraction")
    extracted = subprocess.run(
        ["sed", "-n", expressions[0], str(README)], capture_output=True, text=True, check=True
    ).stdout
    assert extracted == marked_command(README.read_text(encoding="utf-8"), TEST_MARKER) + "\n"
    assert re.search(r'bash -c "[^"]*\$test_command"', script), ".ci/run does not run $test_command"


def test_the_test_command_uses_the_constraints_file():
    words = _pip_install_args(marked_command(README.read_text(encoding="utf-8"), TEST_MARKER), ".[test]")
    assert _constraint_files(words) == [CONSTRAINTS], words


def test_every_test_extra_is_pinned_by_the_constraints():
    """The constraints file the test command names pins each ``test`` extra of setup.py with ``==``."""
    words = _pip_install_args(marked_command(README.read_text(encoding="utf-8"), TEST_MARKER), ".[test]")
    for name in _constraint_files(words):
        path = ROOT / name
        if not path.exists():
            pytest.skip(f"{name}, named by README.md's test command, is not in this checkout yet")
        problems = unpinned(setup_extras(ROOT / "setup.py"), path.read_text(encoding="utf-8"))
        assert not problems, f"{name} does not pin setup.py's test extras:\n" + "\n".join(problems)


def test_ci_installs_the_export_extra_pinned_by_the_same_constraints():
    """.ci/run adds the ``export`` extra (its tests skip without it) from the same constraints file, which pins
    each of its packages."""
    script = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    (line,) = [
        line for line in script.splitlines() if line.startswith("pip install") and "[test,export]" in line
    ]
    words = _pip_install_args(line, ".[test,export]")
    assert _constraint_files(words) == [CONSTRAINTS], words
    problems = unpinned(
        setup_extras(ROOT / "setup.py", "export"), (ROOT / CONSTRAINTS).read_text(encoding="utf-8")
    )
    assert not problems, f"{CONSTRAINTS} does not pin setup.py's export extra:\n" + "\n".join(problems)


def test_the_pin_check_finds_missing_and_wrong_pins():
    extras = [
        Requirement(s) for s in ("pytest", "ruff==0.17.7", "numpy<2", "Nuscenes_Devkit>=1.1.10", "tqdm")
    ]
    constraints = (
        "# pinned\npytest==8.3.0\nruff==0.17.6\nnumpy==2.1.0\nnuscenes-devkit==1.1.11  # ok\ntqdm>=4\n"
    )
    assert unpinned(extras, constraints) == [
        "ruff: pinned to 0.17.6, outside the extra's ==0.17.7",
        "numpy: pinned to 2.1.0, outside the extra's <2",
        "tqdm: not pinned with == (tqdm)",
    ]
