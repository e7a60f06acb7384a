"""The project's files describe the project as it is, for its users.

The README is an entry point of at most 150 lines; no tracked text file tells the history of its
making (the word "session", references to a numbered issue tracker that ships with no clone) or
points at the machine it was made on; every results folder is listed in the results index and
says how it was made.
"""
from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
TEXT_SUFFIXES = {".md", ".py", ".yaml", ".yml", ".json", ".txt", ".sh", ".toml", ".tex", ".csv", ".cfg", ".ini"}
SESSION = re.compile(r"\bsessions?\b", re.I)
PYTEST_SCOPE = re.compile(r"""scope\s*=\s*["']session["']""")  # pytest's own fixture scope is not history
ISSUE = re.compile(r"\bissues?[- ]?#?\d+|(?<![\w&/])#\d{1,4}\b", re.I)
MACHINE_PATH = re.compile(r"(?<![\w.])/(work|root|home/\w+)/")


def tracked_text_files() -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: the tracked files are unknown")
    names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    files = [ROOT / n for n in names.split("\0") if n]
    return [f for f in files if f.suffix in TEXT_SUFFIXES or f.name == "run"]


def offending_lines(pattern: re.Pattern, allow: re.Pattern | None = None) -> list[str]:
    hits = []
    for path in tracked_text_files():
        if path == Path(__file__) or not path.is_file():
            continue
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if pattern.search(allow.sub("", line) if allow else line):
                hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:120]}")
    return hits


def test_the_patterns_catch_what_they_are_for():
    assert SESSION.search("Session 29 drove Table 2") and SESSION.search("the session-5 benchmark")
    assert not SESSION.search(PYTEST_SCOPE.sub("", '@pytest.fixture(scope="session")'))
    for text in ("issue 11 asks", "Issue-16", "(issues 11 and 15)", "see #16", "issue #3"):
        assert ISSUE.search(text), text
    for text in ("an issue of precision", "colour #ff0000", "x[#]", "&#39;"):
        assert not ISSUE.search(text), text
    assert MACHINE_PATH.search("cache_dir: /work/cache26") and MACHINE_PATH.search('"/root/.cache/x"')
    assert not MACHINE_PATH.search("docs/work/x") and not MACHINE_PATH.search("./work/x")


def test_no_history_words_in_tracked_text():
    hits = offending_lines(SESSION, PYTEST_SCOPE)
    assert not hits, "history in the product (say what holds now; history goes to CHANGELOG.md):\n" + "\n".join(hits[:40])


def test_no_issue_tracker_references():
    hits = offending_lines(ISSUE)
    assert not hits, "references to an issue tracker that ships with no clone:\n" + "\n".join(hits[:40])


def test_no_path_of_the_machine_a_file_was_made_on():
    hits = offending_lines(MACHINE_PATH)
    assert not hits, "absolute paths of a build machine:\n" + "\n".join(hits[:40])


def test_readme_is_an_entry_point():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines; the entry point keeps to 150"
    text = "\n".join(lines)
    for heading in ("## The two commands", "## Composing experiments", "## Results", "## Documentation"):
        assert heading in text, heading
    for link in re.findall(r"\]\(((?:docs/|CHANGELOG)[^)#]*)\)", text):
        assert (ROOT / link).exists(), f"README links {link}, which does not exist"


def test_every_results_folder_is_indexed_and_says_how_it_was_made():
    index = (RESULTS / "README.md").read_text()
    folders = sorted(p for p in RESULTS.iterdir() if p.is_dir())
    assert folders
    for folder in folders:
        assert f"({folder.name}/" in index, f"docs/results/README.md does not list {folder.name}/"
        readme = folder / "README.md"
        assert readme.is_file(), f"{folder.name}/ has no README.md"
        assert "python -m trainers." in readme.read_text(), f"{folder.name}/README.md gives no command"


def test_readme_headline_table_is_the_reports():
    from trainers.report import headline

    table = headline.headline_table(RESULTS)
    assert table, "no published runs under docs/results/{table1,table2,noise_sweep}/runs"
    assert headline.embedded((ROOT / "README.md").read_text()) == table, (
        "README's headline table differs from the published runs: "
        "python -m trainers.report --headline docs/results --readme README.md")


def test_headline_control_is_the_strongest_and_blind_stands_in_across_p():
    from trainers.report.headline import embed, embedded, strongest_blind

    agg = {("blind", "overtaking", 0.3): {"n": 2, "auroc": (0.58, 0.01)},
           ("a2maml", "overtaking", 0.3): {"n": 2, "auroc": (0.85, 0.01), "sensors_none_auroc": (0.60, 0.0)},
           ("a2maml", "overtaking", 0.7): {"n": 2, "auroc": (0.74, 0.01), "sensors_none_auroc": (0.50, 0.0)}}
    assert strongest_blind(agg, "overtaking", 0.3) == 0.60  # the method's own blackout is stronger here
    assert strongest_blind(agg, "overtaking", 0.7) == 0.58  # blind reads no sensor: its p = 0.3 runs stand in
    assert strongest_blind(agg, "left_turn", 0.3) is None
    text = "a\n<!-- headline: python -m trainers.report --headline docs/results -->\nold\n<!-- /headline -->\nz\n"
    assert embedded(embed(text, ["| x |", "| y |"])) == ["| x |", "| y |"]
    assert embed(text, ["| x |"]).startswith("a\n") and embed(text, ["| x |"]).endswith("z\n")
    with pytest.raises(ValueError, match="markers"):
        embed("no markers", ["| x |"])


PATH_REF = re.compile(r"\b((?:trainers|a2maml|benchmarks|tests|conf)/[A-Za-z0-9_/.-]+\.(?:py|yaml|sh|md))\b")
DOTTED_REF = re.compile(r"(?<![\w./-])((?:trainers|a2maml)(?:\.[A-Za-z_][A-Za-z0-9_]*)+)")


def _resolves(dotted: str) -> bool:
    """Whether ``dotted`` names a module, or an attribute of one (a function, class, constant)."""
    import importlib

    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for name in parts[cut:]:
            if not hasattr(obj, name):
                return False
            obj = getattr(obj, name)
        return True
    return False


def test_every_file_and_module_the_docs_and_comments_name_exists():
    missing = []
    for path in tracked_text_files():
        if "runs" in path.relative_to(ROOT).parts or path == Path(__file__) or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        missing += [f"{path.relative_to(ROOT)}: {ref}" for ref in sorted(set(PATH_REF.findall(text)))
                    if not (ROOT / ref).exists()]
        if path.suffix == ".md":
            refs = {r.removesuffix(".py") for r in DOTTED_REF.findall(text) if not r.endswith((".yaml", ".md"))}
            refs -= {"a2maml"}
            missing += [f"{path.relative_to(ROOT)}: {ref}" for ref in sorted(refs) if not _resolves(ref)]
    assert not missing, "names of files or modules that do not exist:\n" + "\n".join(missing)
