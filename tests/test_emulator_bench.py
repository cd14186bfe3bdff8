"""`bench emulators` times each emulator's real per-cycle work: the KUKA cycle must run its contact model
(probe in the gelatin) and send FRI monitoring, the F/T sample must produce frames."""

from __future__ import annotations

from spinemotion.mock_hw.emulator_bench import cpu_us_per_call, ft_sample, kuka_cycle


def test_kuka_cycle_is_timed_in_contact_with_the_phantom() -> None:
    result = kuka_cycle(300)
    assert result["in_contact"]
    assert result["monitoring_sent"] >= 300 // 5  # every 5th cycle at the 5 ms send period
    assert result["us_per_cycle"] > 0


def test_ft_sample_is_timed_at_the_rigs_sensor_rate(tmp_path) -> None:
    assert ft_sample(300, "configs/mock.yaml")["rate_hz"] == 250  # the mock rig's ft.rate_hz
    config = tmp_path / "rig.yaml"
    config.write_text("ft:\n  rate_hz: 500\n")
    result = ft_sample(300, str(config))
    assert result["us_per_sample"] > 0 and result["rate_hz"] == 500
    assert result["core_percent"] == round(result["us_per_sample"] * 500 / 1e4, 1)


def test_cpu_us_per_call_counts_cpu_not_sleep() -> None:
    import time

    assert cpu_us_per_call(lambda i: time.sleep(0.002), 20) < 1000  # sleeping is not CPU time
