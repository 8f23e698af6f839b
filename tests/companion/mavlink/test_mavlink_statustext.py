"""The one STATUSTEXT rate limit (pure policy, explicit times) and the reboot detector."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.mavlink.autopilot import BootVerdict, BootWatch
from companion.mavlink.statustext import StatusTextLimiter, with_count


def limiter(**kw: object) -> StatusTextLimiter:
    base: dict[str, object] = {"rate_hz": 2.0, "burst": 8, "repeat_s": 10.0}
    base.update(kw)
    return StatusTextLimiter(**base)  # type: ignore[arg-type]


def test_distinct_texts_go_out_at_once_within_the_burst() -> None:
    lim = limiter()
    out = [a for k in range(8) for a in lim.offer(0.0, 4, f"text {k}")]
    assert [a.text for a in out] == [f"text {k}" for k in range(8)]
    assert lim.offer(0.0, 4, "ninth") == []  # no token left: it waits ...
    assert lim.due(0.4) == []
    assert [a.text for a in lim.due(0.5)] == ["ninth"]  # ... for the next one (2/s)


def test_repeats_are_summarised_once_per_interval() -> None:
    """The issue's 32 refused origins in 2 s: one text now, one "(x31)" summary later."""
    lim = limiter()
    out = []
    for k in range(32):
        out += lim.offer(k * 2.0 / 32, 4, "origin refused", key="origin")
    assert [a.text for a in out] == ["origin refused"]
    assert lim.due(9.9) == []
    summary = lim.due(10.0)
    assert [(a.text, a.count) for a in summary] == [("origin refused (x31)", 31)]
    st = lim.stats()
    assert (st.offered, st.sent, st.summarised, st.dropped, st.pending) == (32, 2, 31, 0, 0)


def test_a_key_coalesces_texts_that_differ() -> None:
    lim = limiter()
    out = []
    for port in range(300):
        out += lim.offer(port * 0.02, 2, f"impostor 127.0.0.1:{port}", key="impostor")
    out += lim.due(20.0)
    assert [a.text for a in out] == ["impostor 127.0.0.1:0", "impostor 127.0.0.1:299 (x299)"]


def test_overflow_is_counted_in_one_summary_and_severe_texts_go_first() -> None:
    lim = limiter(burst=4, max_pending=4)
    sent = [a.text for k in range(4) for a in lim.offer(0.0, 6, f"info {k}")]
    assert len(sent) == 4
    for k in range(10):
        lim.offer(0.0, 6, f"later {k}")
    lim.offer(0.0, 2, "critical")
    assert lim.stats().dropped > 0
    released = [a.text for t in range(1, 40) for a in lim.due(t * 0.5)]
    assert released[0] == "critical"
    overflow = [t for t in released if "not sent (rate limit)" in t]
    assert len(overflow) == 1
    assert lim.stats().dropped == 0 and lim.stats().pending == 0


def test_the_count_survives_the_longest_text() -> None:
    text = with_count("x" * 300, 12, 200)
    assert len(text) == 200 and text.endswith(" (x12)")
    assert with_count("a", 1, 200) == "a"


def test_bad_settings_raise() -> None:
    for kw in ({"rate_hz": 0.0}, {"burst": 0}, {"repeat_s": -1.0}):
        with pytest.raises(ValueError):
            limiter(**kw)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0.0, 0.5), st.integers(0, 7), st.integers(0, 40), st.sampled_from([1, 4])
        ),
        max_size=300,
    )
)
def test_never_more_than_burst_plus_rate_and_nothing_lost(
    offers: list[tuple[float, int, int, int]],
) -> None:
    """Whatever is offered: packets sent in [0, t] <= burst + rate * t, and every offered
    text is sent, summarised, dropped-and-counted or still pending."""
    lim = StatusTextLimiter(rate_hz=2.0, burst=8, repeat_s=3.0, cost=lambda text: len(text) // 10)
    t = 0.0
    packets = 0
    texts = {1: "a" * 10, 4: "b" * 40}
    represented = 0
    for dt, sev, k, size in offers:
        t += dt
        for a in lim.offer(t, sev, texts[size] + str(k % 3), key=str(k)):
            packets += len(a.text) // 10
            represented += a.count
        assert packets <= 8 + 2.0 * t + 1e-9
    for step in range(1, 200):
        for a in lim.due(t + step * 0.5):
            packets += len(a.text) // 10
            represented += a.count
    st_ = lim.stats()
    assert st_.pending == 0 and st_.dropped == 0
    assert represented == st_.offered == len(offers)


# ---------------------------------------------------------------- reboot detection


def stream(w: BootWatch, t0: float, t1: float, boot0: int, dt: float = 0.1) -> list[BootVerdict]:
    """time_boot_ms from ``boot0`` at t0, every dt until t1."""
    out = []
    n = round((t1 - t0) / dt)
    for k in range(n):
        t = t0 + k * dt
        out.append(w.observe(boot0 + round((t - t0) * 1000), t))
    return out


def test_a_boot_clock_going_back_without_a_gap_is_no_reboot() -> None:
    w = BootWatch()
    assert set(stream(w, 0.0, 5.0, 60_000)) == {BootVerdict.SAME_BOOT}
    assert w.observe(5, 5.0) is BootVerdict.IGNORED  # the fake reboot
    assert set(stream(w, 5.0, 6.0, 100)) == {BootVerdict.IGNORED}  # consistent, still no gap
    assert w.observe(10_000_000, 6.0) is BootVerdict.IGNORED  # nor a clock far ahead
    assert w.observe(66_000, 6.0) is BootVerdict.SAME_BOOT  # the real one goes on
    assert w.reboots == 0 and w.ignored == 12


@pytest.mark.parametrize("new_boot0", [500, 30_000, 200_000])
def test_a_gap_and_a_new_boot_clock_over_three_messages_is_a_reboot(new_boot0: int) -> None:
    """Lower or *higher* than before: what counts is that it is not where the old clock would
    be after the gap (60 s + 10 s)."""
    w = BootWatch()
    stream(w, 0.0, 5.0, 60_000)
    w.link_lost(8.0)
    got = stream(w, 15.0, 15.3, new_boot0)
    assert got == [BootVerdict.EVIDENCE, BootVerdict.EVIDENCE, BootVerdict.REBOOTED]
    assert w.reboots == 1 and not w.after_gap
    assert set(stream(w, 15.3, 16.0, new_boot0 + 300)) == {BootVerdict.SAME_BOOT}


def test_a_gap_with_the_same_clock_is_no_reboot() -> None:
    w = BootWatch()
    stream(w, 0.0, 5.0, 60_000)
    w.link_lost(8.0)
    assert w.observe(60_000 + 15_000, 15.0) is BootVerdict.CONTINUED
    assert w.reboots == 0 and not w.after_gap


def test_two_clocks_after_a_gap_do_not_confirm_each_other() -> None:
    w = BootWatch()
    stream(w, 0.0, 5.0, 60_000)
    w.link_lost(8.0)
    verdicts = [w.observe(b, 15.0 + 0.1 * k) for k, b in enumerate([500, 9_000, 600, 9_200])]
    assert BootVerdict.REBOOTED not in verdicts
