"""The README's main job on a tiny budget: train, evaluate OOD1/OOD2, print the table, write a GIF."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import load_script
from PIL import Image


@pytest.mark.long
@pytest.mark.slow
def test_quickstart_tiny_budget(tmp_path, capsys):
    mod = load_script("quickstart")
    out = tmp_path / "qs"
    assert mod.main(["--steps", "800", "--episodes", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "in_domain" in printed and "ood1" in printed and "ood2" in printed
    assert "qmix_mlp" in printed and "ff_mlp" in printed
    assert "too small to show FlickerFusion's effect" in printed and "results/evidence/" in printed
    results = json.loads((out / "results.json").read_text())
    for method in ("qmix_mlp", "ff_mlp"):
        assert set(results[method]) == {"in_domain", "ood1", "ood2"}
        assert all(len(r["team_returns"]) == 2 for r in results[method].values())
    with Image.open(out / "spread_ff_mlp_ood2.gif") as im:
        assert im.n_frames == 101
    with pytest.raises(SystemExit):
        mod.main(["--methods", "nope"])


def test_quickstart_points_at_a_committed_evidence_table() -> None:
    mod = load_script("quickstart")
    root = Path(__file__).resolve().parents[1]
    note = mod.budget_note("spread", 150_000, {"ff_mlp": 0.73})
    target = next(w for w in note.split() if w.startswith(mod.EVIDENCE_DIR))
    table = root / target
    assert table.is_file(), table
    assert "ff_mlp against qmix_mlp" in table.read_text()
