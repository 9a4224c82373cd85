"""Every vbmsweep command the README shows (issue 14: "every example query and command checked by
a test that runs it").

* Every command (shell blocks and inline ``.venv/bin/vbmsweep ...`` code) parses with the CLI's own
  parser, and every experiment file it names loads and validates.
* The cheap ones run as written, in a scratch folder: ``bounds``, ``simulate``, ``figures``,
  ``audit``.
* The tutorial runs as written (run, query, map, compare, report of experiments/tutorial.toml, the
  file it shows), its query must answer its question (one row per depth, a lowest bounded U_switch
  that rises with depth), and the Python examples run as written after it.
* The sweeps themselves (``run`` of the shipped experiments, ``compare``, ``falsify``,
  ``energy-report``, ``map`` of their datasets) take minutes to hours; they are parsed and their
  inputs validated here, and the same code paths run on small experiments in test_sweeps.py,
  test_theorem.py, test_energy.py and test_maps.py.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
EXE = str(Path(sys.executable).with_name("vbmsweep"))
RUN_AS_WRITTEN = {"bounds", "simulate", "figures", "audit"}


def _placeholder(word: str) -> bool:
    """A synopsis word such as DATASET, EXP.toml, N or [--json], not a value to run."""
    return "[" in word or "…" in word or bool(re.fullmatch(r"[A-Z][A-Z_]*(\.\w+)?|.*=[A-Z_]+", word))


def _shell_lines() -> list[str]:
    """Logical command lines of the README's bash blocks (a quoted string may span lines), and its
    inline `vbmsweep ...` code that names real inputs (not a synopsis with placeholders)."""
    text = README.read_text()
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        pending = ""
        for line in block.splitlines():
            pending = f"{pending}\n{line}" if pending else line
            try:
                shlex.split(pending, comments=True)
            except ValueError:  # an open quote: the command goes on
                continue
            out.append(pending)
            pending = ""
    for code in re.findall(r"`((?:\.venv/bin/)?vbmsweep [^`]+)`", text):
        words = code.split()[1:]
        if len(words) > 1 and not any(_placeholder(w) for w in words):  # `vbmsweep report` alone names it
            out.append(code if code.startswith(".venv") else ".venv/bin/" + code)
    return out


def readme_commands() -> list[list[str]]:
    """Each vbmsweep invocation as argv (without the program), loops expanded, redirections dropped."""
    cmds = []
    for line in _shell_lines():
        loop = re.match(r"\s*for (\w+) in ([^;]+); do (.*); done", line)
        bodies = [loop.group(3).replace(f"${loop.group(1)}", v) for v in loop.group(2).split()] if loop else [line]
        for body in bodies:
            cmd: list[str] = []
            words = iter(shlex.split(body, comments=True) + ["&&"])
            for w in words:
                if w in ("&&", ";", "|"):
                    if cmd and cmd[0].endswith("bin/vbmsweep"):
                        cmds.append(cmd[1:])
                    cmd = []
                elif w == ">":
                    next(words)  # the redirection target
                else:
                    cmd.append(w)
    unique = {tuple(c): c for c in cmds}  # in README order
    return list(unique.values())


COMMANDS = readme_commands()


def test_the_readme_shows_the_commands_this_test_expects():
    names = {c[0] for c in COMMANDS if c}
    assert {"run", "query", "compare", "falsify", "audit", "bounds", "map", "energy-report", "figures",
            "simulate", "refine", "report"} <= names, names
    assert len(COMMANDS) >= 15


@pytest.mark.parametrize("argv", COMMANDS, ids=[" ".join(c)[:60] for c in COMMANDS])
def test_every_readme_command_parses_and_names_valid_inputs(argv):
    from vbmsweep.cli import build_parser
    from vbmsweep.sweep.config import load

    if "--help" in argv:
        with pytest.raises(SystemExit) as done:
            build_parser().parse_args(argv)
        assert done.value.code == 0
        return
    args = build_parser().parse_args(argv)  # exits (fails the test) on an unknown option or a bad value
    for word in argv:
        if word.endswith(".toml"):
            assert len(load(REPO / word)) > 0, word
    if getattr(args, "experiment", None):
        load(REPO / args.experiment)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    (d / "experiments").symlink_to(REPO / "experiments")
    (d / "results").mkdir()
    return d


@pytest.mark.parametrize("argv", [c for c in COMMANDS if c[0] in RUN_AS_WRITTEN],
                         ids=[" ".join(c)[:60] for c in COMMANDS if c[0] in RUN_AS_WRITTEN])
def test_the_cheap_readme_commands_run_as_written(argv, scratch):
    r = subprocess.run([EXE, *argv], cwd=scratch, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Traceback" not in r.stderr


def _section(title: str) -> str:
    text = README.read_text()
    start = text.index(title)
    end = text.find("\n## ", start + len(title))
    return text[start:end if end != -1 else len(text)]


def _tutorial_commands() -> list[str]:
    """The tutorial's command lines as written (bash blocks of its section, quoted lines joined)."""
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", _section("## Tutorial"), flags=re.S):
        pending = ""
        for line in block.splitlines():
            pending = f"{pending}\n{line}" if pending else line
            try:
                shlex.split(pending, comments=True)
            except ValueError:
                continue
            lines.append(pending)
            pending = ""
    return lines


@pytest.mark.slow
def test_the_readme_tutorial_and_python_example_run_as_written(scratch):
    import json

    import numpy as np

    # the file the tutorial shows is the shipped one
    shown = re.search(r"```toml\n(.*?)```", _section("## Tutorial"), flags=re.S).group(1)
    import tomllib

    assert tomllib.loads(shown) == tomllib.loads((REPO / "experiments" / "tutorial.toml").read_text())
    commands = _tutorial_commands()
    assert [shlex.split(c, comments=True)[1] for c in commands] == ["run", "query", "map", "compare", "report"]
    for line in commands:
        argv = shlex.split(line, comments=True)
        r = subprocess.run([EXE, *argv[1:]], cwd=scratch, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, (line, r.stderr[-2000:])
        assert "Traceback" not in r.stderr
        if argv[1] == "query":  # the question it asks: per depth, the lowest U_switch with no diverged run
            q = subprocess.run([EXE, *argv[1:], "--json"], cwd=scratch, capture_output=True, text=True, timeout=600)
            rows = json.loads(q.stdout)
            rows = rows["rows"] if isinstance(rows, dict) else rows
            depth = np.array([row["z_ref_m"] for row in rows])
            lowest = np.array([row["lowest_bounded_v"] for row in rows])
            assert np.array_equal(depth, [20.0, 40.0, 60.0, 80.0])
            # deeper needs more: from the pressure load (kz/ku) Z_ref up (Table 2's kz/ku = 0.0331 V/m;
            # the grid's step is 0.5 V), and the shallowest depth is bounded from the grid's lowest 2 V
            assert np.all(np.diff(lowest) >= 0) and lowest[0] == 2.0
            assert 0.0331 * 80.0 <= lowest[-1] <= 0.0331 * 80.0 + 1.0
    ds = scratch / "results" / "tutorial"
    assert (ds / "runs").is_dir() and (ds / "report.md").exists() and (ds / "compare" / "compare.md").exists()
    assert (scratch / "results" / "tutorial-map.png").stat().st_size > 10_000
    # the Python examples, as written, in the same folder
    for code in re.findall(r"```python\n(.*?)```", _section("## The Python API"), flags=re.S):
        r = subprocess.run([sys.executable, "-c", code], cwd=scratch, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, (code, r.stderr[-2000:])
    assert (scratch / "results" / "tutorial-map-api.png").stat().st_size > 10_000
