"""Every decimal number and percentage on docs/results.md comes from a results.json its section
cites (a ``Source:`` line), from the paper's values or from the earlier runs that
docs/make_results.py declares (``PAPER``, ``EARLIER``).

Numbers inside code spans (commands, paths) and integers (counts, seeds, N, step counts,
seconds) are not checked. A decimal printed with d decimals matches a numeric leaf of a cited
file rounded to d decimals; a percentage matches a leaf x 100 (a rate) or a leaf, or the gap
|a - b| / |b| between two methods' ``mean_return`` of one file (the page's "ours vs oracle").
"""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "results.md"

_NUMBER = re.compile(r"(?<![\w.])-?\d+(?:\.\d+)?%?(?![\w]|\.\d)")
_SOURCE = re.compile(r"^Source: (.+)$")


def _make_results():
    spec = importlib.util.spec_from_file_location("make_results", ROOT / "docs" / "make_results.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def leaves(obj) -> list[float]:
    """Every number in a JSON value (bools are not numbers)."""
    if isinstance(obj, bool) or obj is None:
        return []
    if isinstance(obj, (int, float)):
        return [float(obj)]
    if isinstance(obj, dict):
        obj = list(obj.values())
    if isinstance(obj, (list, tuple)):
        return [x for v in obj for x in leaves(v)]
    return []


def _gaps(obj) -> list[float]:
    """|a - b| / |b| between the methods' mean returns of a results.json."""
    methods = obj.get("methods") if isinstance(obj, dict) else None
    if not isinstance(methods, dict):
        return []
    means = [m["mean_return"] for m in methods.values()
             if isinstance(m, dict) and isinstance(m.get("mean_return"), (int, float))]
    return [abs(a - b) / abs(b) for a in means for b in means if b]


def sections(text: str) -> list[dict]:
    """The page split at its headings: ``title``, ``sources`` (paths) and ``body``."""
    out = []
    for line in text.splitlines():
        if line.startswith("#"):
            out.append({"title": line, "sources": [], "body": []})
        elif out and (m := _SOURCE.match(line)):
            out[-1]["sources"] += re.findall(r"`([^`]+)`", m.group(1))
        elif out:
            out[-1]["body"].append(line)
    return out


def _prose(lines: list[str]) -> str:
    text = "\n".join(lines)
    text = re.sub(r"`[^`]*`", " ", text)                 # commands and paths
    text = re.sub(r"\b95% CI\b|\d+(?:\.\d+)? [KMG]B\b", " ", text)  # a label, file sizes
    return re.sub(r"!\[[^\]]*\]\([^)]*\)", " ", text)     # figures


def _matches(token: str, numbers: list[float], gaps: list[float]) -> bool:
    percent = token.endswith("%")
    value = token.rstrip("%")
    decimals = len(value.split(".")[1]) if "." in value else 0
    want = float(value)

    def same(x: float) -> bool:
        return f"{x:.{decimals}f}" == f"{want:.{decimals}f}" or (
            want == 0 and abs(x) < 0.5 * 10 ** -decimals)

    if percent:
        return any(same(100 * x) or same(x) for x in numbers) or any(same(100 * g) for g in gaps)
    return any(same(x) for x in numbers)


def unsourced(text: str, *, root: Path = ROOT, allowed=(), derive=None) -> list[str]:
    """The decimals and percentages of ``text`` (a results page) that no cited file holds.

    ``allowed``: numbers declared elsewhere; ``derive(data)``: further numbers computed from a
    cited file (the page's recomputed standard errors)."""
    allowed = list(allowed)
    problems = []
    for section in sections(text):
        numbers, gaps = list(allowed), []
        for path in section["sources"]:
            data = json.loads((root / path).read_text())
            numbers += leaves(data) + (derive(data) if derive else [])
            gaps += _gaps(data)
        for token in _NUMBER.findall(_prose(section["body"])):
            if ("." in token or token.endswith("%")) and not _matches(token, numbers, gaps):
                problems.append(f"{section['title']}: {token}")
    return problems


def declared(module) -> list[float]:
    """The numbers make_results.py declares: the paper's and the earlier runs'."""
    return leaves(module.PAPER) + leaves([e["value"] for e in module.EARLIER.values()])


def recomputed(module):
    """The numbers make_results.py recomputes from a file's stored numbers: the errors
    (``error``) and a model check's median identification steps."""
    def derive(data: dict) -> list[float]:
        median = module.identification_median(data) if "tasks" in data else None
        out = [] if median is None else [median]
        for summary in (data.get("methods") or {}).values():
            for final in (False, True):
                if ("final_stderr" if final else "stderr") in summary and "trials" in data:
                    e = module.error(data, summary, final=final)
                    out += [e["stderr"], *(e["ci95"] or [])]
        return out
    return derive


def test_every_number_on_the_results_page_has_a_source():
    module = _make_results()
    assert unsourced(PAGE.read_text(), allowed=declared(module), derive=recomputed(module)) == []


def test_every_section_with_numbers_cites_a_file():
    for section in sections(PAGE.read_text()):
        tokens = [t for t in _NUMBER.findall(_prose(section["body"])) if "." in t or "%" in t]
        if tokens:
            assert section["sources"], section["title"]
            for path in section["sources"]:
                assert (ROOT / path).is_file(), path


def test_the_checker_finds_a_made_up_number(tmp_path):
    (tmp_path / "r.json").write_text(json.dumps(
        {"methods": {"ours": {"mean_return": -69.5012, "rate": 0.983},
                     "oracle": {"mean_return": -66.51}}, "threshold": -315.8}))
    good = ("# Results\n\n## A\n\nSource: `r.json`\n\nours -69.50 (98.3%, 4.5% off the oracle), "
            "threshold -315.8, N = 200, `--belief-floor 1e-6 --max-frames 2.5`\n")
    assert unsourced(good, root=tmp_path) == []
    assert unsourced(good.replace("-69.50", "-69.40"), root=tmp_path) == ["## A: -69.40"]
    assert unsourced(good.replace("98.3%", "97.3%"), root=tmp_path) == ["## A: 97.3%"]
    # a section's numbers come from its own Source line, not from another section's
    assert unsourced(good + "\n## B\n\nours -69.50\n", root=tmp_path) == ["## B: -69.50"]
    assert unsourced(good.replace("-69.50", "-12.25"), root=tmp_path,
                     allowed=[-12.25]) == []                                    # declared


def test_earlier_runs_match_the_files_they_cite():
    """An EARLIER number names the commit and file it was read from; check it where the git
    history is there."""
    import subprocess

    module = _make_results()
    checked = 0
    for name, entry in module.EARLIER.items():
        if "commit" not in entry:
            continue
        shown = subprocess.run(["git", "show", f"{entry['commit']}:{entry['file']}"], cwd=ROOT,
                               capture_output=True, text=True)
        if shown.returncode != 0:
            continue
        value = json.loads(shown.stdout)
        for key in entry["key"]:
            value = value[key]
        decimals = len(str(entry["value"]).split(".")[1]) if "." in str(entry["value"]) else 0
        assert round(value, decimals) == entry["value"], name
        checked += 1
    if not checked:
        pytest.skip("no git history here")


def misplaced_notes(text: str, notes: dict[str, str]) -> list[str]:
    """The notes of ``notes`` (results file -> note) that are not in the section whose own file
    (the first of its ``Source:`` line) is theirs, or that the page does not print once."""
    problems = []
    for section in sections(text):
        body = "\n".join(section["body"])
        own = section["sources"][0] if section["sources"] else None
        problems += [f"{section['title']}: the note of {path}" for path, note in notes.items()
                     if note in body and path != own]
    problems += [f"{path}: printed {text.count(note)} times" for path, note in notes.items()
                 if text.count(note) != 1]
    return problems


_COUNTS = {"One": 1, "Two": 2, "Three": 3, "Four": 4, "Five": 5, "Six": 6, "Seven": 7,
           "Eight": 8, "Nine": 9, "Ten": 10}
_TRIALS = re.compile(r"\b(\d+|" + "|".join(_COUNTS) + r") trials?\b")


def disagreeing_notes(text: str, *, root: Path = ROOT) -> list[str]:
    """Run sections (``###``) whose prose says a trial count, or a scratch baseline, that their
    own results file does not have."""
    problems = []
    for section in sections(text):
        if not section["title"].startswith("### ") or not section["sources"]:
            continue
        data = json.loads((root / section["sources"][0]).read_text())
        if "trials" not in data:
            continue
        body = _prose(section["body"])
        for word in _TRIALS.findall(body):
            if int(_COUNTS.get(word, word) if not word.isdigit() else word) != data["trials"]:
                problems.append(f"{section['title']}: '{word} trials' (the file: {data['trials']})")
        scratch = "scratch" in data.get("methods", {})
        if scratch and "without the scratch baseline" in body:
            problems.append(f"{section['title']}: says no scratch baseline; the file has one")
        if not scratch and "with the scratch baseline" in body:
            problems.append(f"{section['title']}: says a scratch baseline; the file has none")
    return problems


def test_each_note_is_the_note_of_its_own_results_file():
    """A note is keyed by the results file of its section, not by domain: two runs of one
    domain (far and near-duplicate targets on 2-D Navigation) each get their own."""
    module = _make_results()
    for path in module.NOTES:
        assert (ROOT / path).is_file(), path
    assert misplaced_notes(PAGE.read_text(), module.NOTES) == []


def test_each_run_section_states_its_own_runs_trials():
    assert disagreeing_notes(PAGE.read_text()) == []


def test_the_note_checks_find_a_note_of_another_file(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"trials": 1, "methods": {"scratch": {}}}))
    (tmp_path / "b.json").write_text(json.dumps({"trials": 10, "methods": {}}))
    notes = {"a.json": "One trial, with the scratch baseline.",
             "b.json": "Ten trials, without the scratch baseline."}
    good = ("# R\n\n### A\n\nSource: `a.json`\n\n" + notes["a.json"]
            + "\n\n### B\n\nSource: `b.json`, `a.json`\n\n" + notes["b.json"] + "\n")
    assert misplaced_notes(good, notes) == [] and disagreeing_notes(good, root=tmp_path) == []
    swapped = good.replace(notes["a.json"], notes["b.json"], 1)      # A printed B's note
    assert misplaced_notes(swapped, notes) == [
        "### A: the note of b.json", "a.json: printed 0 times", "b.json: printed 2 times"]
    assert disagreeing_notes(swapped, root=tmp_path) == [
        "### A: 'Ten trials' (the file: 1)", "### A: says no scratch baseline; the file has one"]
