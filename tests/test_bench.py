"""Each bench mode runs briefly, reports every figure, and leaves no process behind."""

from __future__ import annotations

import json
import math
import subprocess

import pytest

from tests.helpers import ENTRY as POWERBEAM
from tests.helpers import descendants

pytestmark = pytest.mark.hil  # services as processes / Zenoh sessions (`-m "not hil"` skips)

FIGURES = ("rtt_p50_us", "rtt_p90_us", "rtt_p99_us", "rtt_p999_us", "rtt_max_us", "jitter_us", "exchanges_per_s")


def bench(*args: str) -> dict:
    out = subprocess.run(POWERBEAM + ["bench", *args, "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert not descendants()
    return json.loads(out.stdout)


def test_bench_latency_reports_every_figure(tmp_path) -> None:
    plot = tmp_path / "rtt.png"
    # 0.5 s per case and round: the controller's 200 warm-up exchanges leave a few hundred measured ones even on a
    # slow day (at 0.25 s, ~900 exchanges/s left some rounds none and no stages to break down).
    r = bench("latency", "--duration", "1.0", "--rounds", "2", "--quiet", "--plot", str(plot), "--zenoh-threads",
              "zenoh")
    assert set(r["cases"]) == {"raw", "loop_null", "loop_spgd"} and r["rounds"] == 2
    assert r["wait"] == {"spin_us": 0.0, "cpus": [], "strategy": "block"}  # every process alike, and said
    assert r["zenoh_threads"] == "zenoh"  # what every ping, plant and controller says it ran
    for name, case in r["cases"].items():
        for key in FIGURES:
            assert isinstance(case[key], (int, float)), (name, key)
        assert case["exchanges"] > 50 and case["rtt_p50_us"] > 0
    # The same work on both sides: the raw ping reads each reply's head-sized attachment, as SPGD's and the
    # null controller read each frame's head, and no payload.
    assert r["payload_bytes"]["frame_head"] > 0
    assert all(case["frames_from_head"] >= case["exchanges"] for case in r["cases"].values())
    # The raw ping-pong has no compute budget: its overruns are not a number (n/a), the loops' are counted.
    assert r["cases"]["raw"]["overruns"] is None
    assert all(isinstance(r["cases"][c]["overruns"], int) for c in ("loop_null", "loop_spgd"))
    assert set(r["ratios"]) == {"p50", "p99", "rate"} and all(v > 0 for v in r["ratios"].values())
    f = r["freerun"]
    assert f["command_age_p50_us"] > 0 and 0 <= f["answered_in_budget_fraction"] <= 1
    assert plot.stat().st_size > 1000
    # --breakdown's table: every stage of both sides, each a positive mean; the parts add up to the RTT.
    for name in ("loop_null", "loop_spgd"):
        b = r["cases"][name]["breakdown"]
        assert list(b["controller_us"]) == ["copy", "parse", "step", "encode", "put"]
        assert list(b["plant_us"]) == ["copy", "decode", "compute", "encode", "put"]
        assert all(v > 0 for v in [*b["controller_us"].values(), *b["plant_us"].values()])
        parts = b["controller_us"]["put"] + sum(b["plant_us"].values()) + b["transport_us"]
        assert parts == pytest.approx(b["rtt_mean_us"])
        assert b["exchange_us"] > b["rtt_mean_us"]
        # Beside it, the same calls in one process: every stage a positive mean over the measured exchanges.
        hot = r["cases"][name]["hot"]
        assert list(hot["plant_us"]) == ["decode", "compute", "encode"]
        assert list(hot["controller_us"]) == ["parse", "step", "encode"]
        assert all(v > 0 for v in [*hot["plant_us"].values(), *hot["controller_us"].values()])


def test_hot_exchange_runs_the_loop_it_times() -> None:
    """The in-process reference closes the loop it times: one frame per command, the warm-up's included."""
    from powerbeam.bench import hot_exchange

    for controller in ("none", "spgd"):
        hot = hot_exchange(controller, exchanges=40, warmup=10)
        assert hot["exchanges"] == 40 and hot["frames"] == 50, controller


def test_breakdown_counts_the_rounds_that_passed_the_warm_up() -> None:
    from powerbeam.bench import breakdown

    ctl = {"copy": 1.0, "parse": 2.0, "step": 3.0, "encode": 4.0, "put": 5.0}
    pla = {"copy": 1.0, "decode": 1.0, "compute": 10.0, "encode": 2.0, "put": 6.0}
    short = {"stages_us": None, "plant_stages_us": dict(pla, compute=99.0)}  # a round inside the warm-up
    b = breakdown([{"stages_us": ctl, "plant_stages_us": pla}, short], rtt_mean_us=100.0)
    assert b["plant_us"] == pla and b["controller_us"] == ctl  # the short round's plant stages are not mixed in
    assert b["transport_us"] == pytest.approx(100.0 - 5.0 - 20.0) and b["exchange_us"] == pytest.approx(110.0)
    assert breakdown([short, short], rtt_mean_us=100.0) is None


def test_bench_recorder_has_zero_loss() -> None:
    r = bench("recorder", "--duration", "0.3", "--compression", "none", "--quiet")
    for name, case in r["cases"].items():
        assert case["recorder"]["zero_loss"], name
        assert case["raw"]["messages_per_s"] > 0 and case["recorder"]["mb_per_s"] > 0 and case["ratio"] > 0


def test_bench_watchdog_reproduces_the_reliability_figure() -> None:
    """docs/reliability.md's watchdog figure comes from this command; the count is in the plant's frames."""
    r = bench("watchdog", "--trials", "2", "--frame-rate", "200", "--watchdog-ms", "50", "--quiet")
    assert len(r["trials"]) == 2 and r["bound_frames"] == 50 // 5 + 2
    for trial in r["trials"]:
        assert math.isfinite(trial["reaction_ms"]) and trial["reaction_ms"] > 0
        # Within watchdog / period + 2 frames of the last applied command. (No lower bound: a plant that falls
        # behind its frame clock on a loaded machine publishes fewer frames per watchdog time.)
        assert 0 < trial["frames_after_last_command"] <= r["bound_frames"]
    assert r["within_bound"]


def test_bench_plant() -> None:
    r = bench("plant", "--preset", "fast", "--backend", "fftw", "--backend", "torch", "--repeats", "1",
              "--frames", "2")
    assert [c["backend"] for c in r["cases"]] == ["fftw", "torch"]
    for c in r["cases"]:
        # Structure and sanity only: speed is the benchmark's to report, not the suite's to assert.
        for key in ("fft_floor_s", "propagation_s", "ratio_to_floor", "frames_per_s"):
            assert math.isfinite(c[key]) and c[key] > 0, (key, c[key])


def test_bench_plant_passes_count_the_propagations_steps() -> None:
    from plant.bench import hot_cache_ratio

    r = bench("plant", "--preset", "fast", "--backend", "fftw", "--repeats", "1", "--frames", "1", "--passes")
    (c,) = r["cases"]
    p = {name: v["calls"] for name, v in c["passes"].items()}
    # The fast preset: 6 vacuum steps through 5 screens; the wind moves every screen alike, so only the
    # first and the last step change frame (a shifted transfer function), the other 4 and the absorber
    # after the last step are plain products.
    assert (p["forward"], p["inverse"], p["absorb_screen"], p["multiply_outer"], p["multiply"]) == (6, 6, 5, 2, 5)
    assert c["fft_pairs"] == 6
    assert all(v["us"] > 0 and v["alone_us"] > 0 and v["cold_us"] > 0
               for name, v in c["passes"].items() if name != "python")
    assert c["hot_cache_ratio"] == pytest.approx(hot_cache_ratio(c["passes"]))  # the printed passes' own figure


def test_hot_cache_ratio_adds_every_pass_at_its_alone_time() -> None:
    """By hand: FFTs 6 x 100 + 6 x 100 = 1,200 us; products 5 x 20 + 5 x 30 + 2 x 25 = 300 us; the rest 60 us
    (as measured inside): (1,200 + 300 + 60) / 1,200 = 1.3. The inside times ("us") do not enter, nor does a
    pass that was not called."""
    from plant.bench import hot_cache_ratio

    def p(calls: int, alone: float | None) -> dict:
        return {"calls": calls, "us": 1e6, "alone_us": alone}

    passes = {"forward": p(6, 100.0), "inverse": p(6, 100.0), "multiply": p(5, 20.0), "absorb_screen": p(5, 30.0),
              "multiply_outer": p(2, 25.0), "unused": p(0, None), "python": {"calls": 0, "us": 60.0, "alone_us": None}}
    assert hot_cache_ratio(passes) == pytest.approx(1.3, rel=1e-12)


def test_bench_controller() -> None:
    r = bench("controller", "--duration", "0.1", "--repeats", "20")
    assert r["spgd"]["k"] == 57 and r["spgd"]["step_us"] > 0 and r["spgd"]["step_with_head_decode_us"] > 0
    for preset in ("paper", "compact"):
        ai = r["ai"][preset]
        assert ai["parameters"] > 0 and 0 < ai["inference_ms"] <= ai["inference_p90_ms"], (preset, ai)
        assert 0 < ai["train_update_ms"] <= ai["train_update_p90_ms"], (preset, ai)


@pytest.mark.slow
def test_bench_latency_long() -> None:
    r = bench("latency", "--duration", "10", "--quiet")
    assert r["cases"]["loop_spgd"]["exchanges"] > 1000


def test_a_disturbed_copy_is_measured_again_not_reported_as_a_negative_floor() -> None:
    """One fresh-clone run (--repeats 1, under the suite's load) measured the copy slower than the whole floor:
    fft_floor_s <= 0. Scripted rounds [floor + copy, propagation + copy, copy]: the first disturbed, the second
    not; the best of both is kept. A measurement that never settles stops after its attempts."""
    from plant.bench import _until_positive

    rounds = iter([[5.0, 6.0, 9.0], [5.5, 6.5, 0.1], [4.0, 4.0, 4.0]])
    assert _until_positive(lambda: next(rounds)) == [5.0, 6.0, 0.1]
    calls = []
    assert _until_positive(lambda: calls.append(1) or [1.0, 1.0, 2.0], attempts=3) == [1.0, 1.0, 2.0]
    assert len(calls) == 4
