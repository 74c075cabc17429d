"""The page's states: the texts the page shows and the controls they allow."""

from __future__ import annotations

from web.dashboard.page import PageState, TrialView


def test_the_trial_view_writes_what_the_page_always_wrote() -> None:
    assert TrialView.STOPPING.text() == "stopping…"
    assert TrialView.FAULTED.text("bus lost") == "faulted: bus lost"
    assert TrialView.FAULTED.text(None) == "faulted"
    assert TrialView.ABORTED.text("ignored") == "aborted"
    assert {v for v in TrialView if v.live} == {TrialView.RUNNING, TrialView.STOPPING}
    assert {v for v in TrialView if v.unfinished} == {
        TrialView.RUNNING,
        TrialView.STOPPING,
        TrialView.ENDING,
    }


def test_only_a_ready_page_starts_and_only_a_running_trial_stops() -> None:
    assert [s for s in PageState if s.can_start] == [PageState.READY]
    assert [s for s in PageState if s.can_stop] == [PageState.RUNNING]
    held = {s for s in PageState if s.holds_setup}
    assert held == {PageState.STARTING, PageState.RUNNING, PageState.STOPPING, PageState.ENDING}
    assert PageState.LATCHED.estop_label == "E-STOP LATCHED"
    assert (PageState.READY.estop_label, PageState.READY.estop_colour) == ("E-STOP", "red")
    assert PageState.LATCHED.clear_colour == "orange" and PageState.READY.clear_colour is None
