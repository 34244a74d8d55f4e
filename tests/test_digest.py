"""``rllib_ff.digest``: the weights digest that checks a refactor moved no learning number.

- ``state_digest`` depends on names, dtypes, shapes and values only, not on insertion order.
- ``compare_digests`` names every key whose digest differs or that one record lacks.
- A seeded digest run is deterministic (the same digest twice, in one process), does gradient
  updates, and another training seed gives another digest.
- ``scripts/weights_digest.py --check`` refuses a file that is no record, naming it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import load_script

from rllib_ff.digest import compare_digests, state_digest, weights_digest


def test_state_digest_sees_values_names_dtypes_and_shapes_not_order() -> None:
    a = {"agent": {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.zeros(3, np.float32)}}
    reordered = {"agent": {"b": np.zeros(3, np.float32), "w": np.arange(6, dtype=np.float32).reshape(2, 3)}}
    assert state_digest(a) == state_digest(reordered)
    changed = [
        {"agent": {**a["agent"], "b": np.array([0, 0, 1e-7], np.float32)}},  # one value
        {"agent": {**a["agent"], "w": a["agent"]["w"].reshape(3, 2)}},  # shape
        {"agent": {**a["agent"], "b": np.zeros(3, np.float64)}},  # dtype
        {"mixer": a["agent"]},  # module name
    ]
    digests = {state_digest(c) for c in changed}
    assert len(digests) == len(changed) and state_digest(a) not in digests


def test_compare_digests_names_moved_and_missing_keys() -> None:
    before = {"spread/qmix_mlp": {"digest": "a"}, "spread/ff_mlp": {"digest": "b"}, "spread/refil": {"digest": "c"}}
    after = {"spread/qmix_mlp": {"digest": "a"}, "spread/ff_mlp": {"digest": "x"}, "spread/vdn": {"digest": "d"}}
    assert compare_digests(before, after) == ["spread/ff_mlp", "spread/refil", "spread/vdn"]
    assert compare_digests(before, before) == []


@pytest.mark.slow
def test_seeded_digest_run_is_deterministic_and_learns(ray_session: None) -> None:
    first = weights_digest("spread", "qmix_mlp")
    again = weights_digest("spread", "qmix_mlp")
    assert first == again
    assert first["num_gradient_updates"] > 0 and first["env_steps"] > 0
    other_seed = weights_digest("spread", "qmix_mlp", seed=1)
    assert other_seed["digest"] != first["digest"], "the digest sees the weights"


def test_check_refuses_a_file_that_is_no_record(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"digests": {}}')
    with pytest.raises(SystemExit) as code:
        load_script("weights_digest").main(["--check", str(bad)])
    err = capsys.readouterr().err
    assert code.value.code == 2 and str(bad) in err and "not a record" in err, err
