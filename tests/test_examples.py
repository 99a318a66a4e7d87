"""The examples as a user runs them: the tour notebook executed cell by cell in a real
kernel, from the repository's folder (where its plug-in paths hold)."""

from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.procs
@pytest.mark.slow
def test_the_tour_notebook_runs_and_shows_what_it_says():
    import jupytext
    from nbclient import NotebookClient

    def files() -> set:
        return {p for p in ROOT.rglob("*") if ".venv" not in p.parts and ".git" not in p.parts
                and "build" not in p.parts and "site" not in p.parts and "__pycache__" not in p.parts}

    before = files()

    nb = jupytext.read(ROOT / "examples" / "tour.py")
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}).execute()
    outputs = {i: c.get("outputs", []) for i, c in enumerate(nb.cells) if c.cell_type == "code"}
    assert not [o for outs in outputs.values() for o in outs if o.get("output_type") == "error"]
    text = "\n".join(o.get("text", "") + str(o.get("data", {}).get("text/plain", ""))
                     for outs in outputs.values() for o in outs)
    assert "synchronized: True" in text and "paper-emu-nonsymmetric" in text
    images = [o for outs in outputs.values() for o in outs if "image/png" in o.get("data", {})]
    assert images  # the figure
    replayed = next(i for i, c in enumerate(nb.cells) if "replay_check()" in c.source)
    assert outputs[replayed][0]["data"]["text/plain"] == "True"
    last = outputs[max(outputs)][0]["data"]["text/plain"]
    assert "examples/cacc.py:PloegCacc" in last and "bargaining" in last
    assert files() - before == set()  # the runs' logs went with them: nothing left in the checkout


def test_the_plugin_the_guide_writes_runs_as_written(tmp_path, monkeypatch):
    """The code of docs/how-to/your-controller.md, as a reader copies it into a file."""
    import coopcruise as cc

    page = (ROOT / "docs" / "how-to" / "your-controller.md").read_text()
    code = page.split("## Writing one", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    (tmp_path / "follow.py").write_text(code)
    monkeypatch.chdir(tmp_path)
    m = cc.simulate(cc.scenario("paper-emu-nonsymmetric", {"controller.kind": "follow.py:FollowThePlan",
                                                           "duration_s": 20})).metrics
    assert m.completed and m.synchronized and m.fallback_steps == 0


@pytest.mark.procs
def test_the_comparison_script_tables_every_controller_as_its_runs_measure_it(tmp_path):
    """`examples/compare_controllers.py` on one short preset: a row per controller, whose
    smallest gap is the one its own run's metrics give."""
    import subprocess
    import sys

    import coopcruise as cc

    out = subprocess.run([sys.executable, str(ROOT / "examples" / "compare_controllers.py"), "leader-brake",
                          "--set", "duration_s=12", "--jobs", "2"], cwd=tmp_path, capture_output=True, text=True,
                         check=True).stdout
    rows = [line for line in out.splitlines() if line.startswith("| leader-brake |")]
    kinds = [r.split("|")[2].strip() for r in rows]
    assert kinds == ["bargaining", "centralized-bargaining", "centralized", "decentralized", "linear-consensus"]
    m = cc.simulate(cc.scenario("leader-brake", {"duration_s": 12, "controller.kind": "decentralized"})).metrics
    cells = [c.strip() for c in rows[3].split("|")]
    assert cells[-3] == f"{m.min_gap_m:.3g}" and cells[-2] == str(m.fallback_steps)
    assert list(tmp_path.iterdir()) == []  # nothing left behind
