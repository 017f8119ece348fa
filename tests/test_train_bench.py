"""`gabl bench train --presets tiny`: the simulated case's prior is at the preset's depth size."""
from training.bench_train import BenchConf, bench_preset


def test_bench_train_runs_a_preset_of_another_depth_size(tmp_path):
    rows = bench_preset("tiny", BenchConf(steps=1, warmup=0, clips=1, clip_len=4), tmp_path, ("fp32",))
    assert [r["precision"] for r in rows] == ["fp32"] and rows[0]["s_per_step"] > 0
