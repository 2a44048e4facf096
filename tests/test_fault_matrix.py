"""``hil faults`` end to end: every expected reaction of the matrix happens on the real bus, the
table and the JSON agree, a reaction not met makes the exit status 3, and a node refuses a fault
it cannot apply.
"""

from __future__ import annotations

import json

import pytest
from helpers_hil import RERUN_OFF, run_hil

from hil.cli import main
from hil.fault_matrix import cases

pytestmark = pytest.mark.bus


def test_every_expected_reaction_happens(tmp_path):
    out = tmp_path / "faults.json"
    run = run_hil(["faults", "--json", out], timeout=280)
    print(run.stdout)
    matrix = json.loads(out.read_text())
    failed = {r["case"]: r["happened"] for r in matrix["cases"] if not r["ok"]}
    assert failed == {} and run.returncode == 0, failed
    assert [r["case"] for r in matrix["cases"]] == [c.name for c in cases()]
    assert f"{len(cases())} of {len(cases())} expected reactions met" in run.stdout
    rows = {r["case"]: r for r in matrix["cases"]}
    # exact accounting where the bus fault is deterministic: every injected frame rejected
    for name in ("commands duplicated", "commands corrupted", "samples corrupted", "babbling node"):
        assert rows[name]["rejected"] == rows[name]["injected"] > 0, rows[name]
    # the watchdog's reaction: 10 ms after the last command, which came at most a period before the
    # fault; the fault's window is in the controller's time, which starts up to 1.5 ms after the plant's
    assert 7.5e-3 <= rows["drop commands 100 ms"]["reaction_s"] <= 11.5e-3
    # rejected duplicates change nothing: in lockstep the run is the run without them, to the bit
    dup = rows["commands duplicated"]
    assert dup["rms_after_mm"] == dup["rms_after_without_fault_mm"]
    # the piston follows the biased signal: 5 mm further off, within the 25 % the check allows
    assert "settled -" in rows["position biased 5 mm"]["happened"]


def test_a_reaction_not_met_exits_3(monkeypatch, capsys):
    import hil.fault_matrix as fm

    monkeypatch.setattr(fm, "baselines", lambda *a, **k: {})
    monkeypatch.setattr(fm, "run_case", lambda case, *a: {"case": case.name, "faults": case.faults, "ok": False,
                                                          "happened": "nothing"})
    assert main(["faults", "--only", "drop commands"]) == 3
    assert "0 of 1 expected reactions met; not met: drop commands 100 ms" in capsys.readouterr().out


def test_a_node_refuses_a_fault_it_does_not_send():
    run = run_hil(["plant", "--duration", 1, "--fault", "drop:ValveCommand", *RERUN_OFF], timeout=60)
    assert run.returncode == 1 and "is sent by the controller: give this fault to hil controller" in run.stderr, run
    run = run_hil(["demo", "--lockstep", "--duration", 1, "--fault", "kill:plant@0.5", *RERUN_OFF], timeout=60)
    assert run.returncode == 1 and "process faults need real time" in run.stderr, run
