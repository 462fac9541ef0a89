"""The experiment scripts' own logic: the ablation script's bookkeeping (budgets kept apart on resume, the verdicts
it writes into docs/results.md, on hand-made records with known answers) and the campaign's checkpoint averaging."""

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "ablation.py"


@pytest.fixture(scope="module")
def ablation():
    spec = importlib.util.spec_from_file_location("ablation_script", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _records(epe_by_variant: dict[str, list[float]], steps: int = 100) -> list[dict]:
    out = []
    for variant, values in epe_by_variant.items():
        for seed, epe in enumerate(values):
            metrics = {"synthetic test": {"epe": epe, "flall": 10 * epe}}
            out.append({"variant": variant, "seed": seed, "steps": steps, "minutes": 1.0, "metrics": metrics,
                        "curve": [(50, epe + 1), (100, epe)]})
    return out


ZERO = {"synthetic test": {"epe": 6.0, "flall": 70.0}, "synthetic validation": {"epe": 6.1, "flall": 71.0}}


def test_summary_separates_a_clear_gain_from_seed_noise(ablation):
    records = _records({"baseline": [5.0, 5.1, 4.9], "+ni": [3.0, 3.1, 2.9], "+nb": [5.3, 4.8, 5.2]})
    text = ablation.summarise(records, ZERO)
    assert "| zero flow | - | 6.000 | 70.0 |" in text
    assert "| baseline | 3 | 5.000 ± 0.100 | 50.0 ± 1.0 |" in text
    assert "+ni lowers the mean EPE by 2.000 px vs the baseline, which exceeds the seed spread" in text
    assert "+nb raises the mean EPE by 0.100 px vs the baseline, which does not exceed the seed spread" in text
    assert "| +ni | -2.000 ± 0.000 (consistent) |" in text
    assert "| +nb | +0.100 ± 0.346 |" in text
    assert text.strip().endswith("Consistent paired differences: +ni on synthetic test.")


def test_paired_view_finds_a_small_shift_that_the_seed_spread_hides(ablation):
    # The seeds differ by 1 px, the variant is 0.1 px better on every seed: unpaired it is noise, paired it is not.
    records = _records({"baseline": [4.0, 5.0, 6.0], "nccflow": [3.9, 4.9, 5.9]})
    text = ablation.summarise(records, ZERO)
    assert "nccflow lowers the mean EPE by 0.100 px vs the baseline, which does not exceed the seed spread" in text
    assert "| nccflow | -0.100 ± 0.000 (consistent) |" in text
    # A sign change across seeds is never consistent, however large the mean.
    text = ablation.summarise(_records({"baseline": [4.0, 5.0, 6.0], "nccflow": [3.0, 4.0, 6.1]}), ZERO)
    assert "Consistent paired differences: none." in text


def test_records_of_other_budgets_are_kept_out_of_a_resume(ablation, tmp_path):
    path = tmp_path / "records.jsonl"
    lines = [json.dumps(r) for r in _records({"baseline": [5.0]}, steps=300) + _records({"baseline": [4.0]}, steps=1500)]
    path.write_text(lines[0] + "\n\n" + lines[1] + "\n")
    assert [r["steps"] for r in ablation.load_records(path, 1500)] == [1500]
    assert ablation.load_records(path, 700) == []
    assert ablation.load_records(tmp_path / "missing.jsonl", 1500) == []
    path.write_text(lines[0] + "\n{not json\n")
    with pytest.raises(SystemExit, match=r"records.jsonl:2: not a JSON record"):
        ablation.load_records(path, 300)


def test_plot_writes_a_png(ablation, tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "ablation.png"
    ablation.plot(_records({"baseline": [5.0, 5.1], "nccflow": [4.0, 4.2]}), ZERO, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


AVERAGE = Path(__file__).resolve().parents[1] / "experiments" / "average_checkpoints.py"


def test_average_checkpoints_writes_the_mean_network_and_refuses_another(tmp_path):
    """experiments/average_checkpoints.py, run as the campaign runs it (a real process on real checkpoint files):
    every weight is the mean of the inputs', the file loads as a network, holds no optimiser state (it is measured,
    never resumed) and records its members; a checkpoint of another network is refused with one line naming it."""
    import subprocess
    import sys

    import torch

    from nccflow.models import build_model
    from nccflow.models.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint

    paths = []
    for step, seed in ((100, 0), (200, 1), (300, 2)):
        torch.manual_seed(seed)
        net = build_model("pwc")
        paths.append(save_checkpoint(tmp_path / f"step_{step}.pt", "pwc", {}, net.state_dict(), step=step,
                                     optimizer={"state": {}, "param_groups": []}))
    out = tmp_path / "mean.pt"
    done = subprocess.run([sys.executable, str(AVERAGE), str(out), *map(str, paths)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    data = load_checkpoint(out)
    members = [load_checkpoint(p)["state_dict"] for p in paths]
    for key, value in data["state_dict"].items():
        if value.is_floating_point():
            torch.testing.assert_close(value, sum(m[key] for m in members) / 3, rtol=1e-6, atol=1e-7)
    some = next(k for k, v in data["state_dict"].items() if v.is_floating_point() and v.numel() > 1)
    assert not torch.equal(data["state_dict"][some], members[-1][some])  # not the last member passed through
    assert data["step"] == 300 and "optimizer" not in data
    assert [m["step"] for m in data["averaged_from"]] == [100, 200, 300]
    model_from_checkpoint(data, out)

    other = save_checkpoint(tmp_path / "other.pt", "pwc", {"num_levels": 4}, build_model("pwc", num_levels=4)
                            .state_dict(), step=1)
    refused = subprocess.run([sys.executable, str(AVERAGE), str(tmp_path / "x.pt"), str(paths[0]), str(other)],
                             capture_output=True, text=True)
    assert refused.returncode != 0 and "other.pt" in refused.stderr and "another network" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.pt").exists()
