"""The skill-graph orchestrator (issue 11): graph logic on a scripted fake monitor, Table II
scoring, refusal of a mismatched bundle, and one short real Meta-World trial on a tiny bundle
(in process and over HTTP: the same numbers)."""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np
import pytest

from rmjax.evaluation import calibration
from rmjax.evaluation.calibration import AlarmState
from rmjax.orchestrator import graph as graph_lib
from rmjax.orchestrator import monitors, scoring
from rmjax.orchestrator.graph import Node, Prediction, TaskGraph

GRAPH = TaskGraph("pick-place", (
    Node("reach", "reach", "back_off"), Node("grasp", "pick", "regrasp"),
    Node("transport", "transport", "back_off", "regrasp"), Node("place", "place", "back_off", "regrasp")),
    max_recoveries=2, confirm_steps=2)


def _play(orchestrator, script):
    """script: [(phase, p_fail, p_comp, skill_done)] -> the skill run after each step."""
    ran = []
    for step, (phase, p_fail, p_comp, done) in enumerate(script):
        orchestrator.update(step, Prediction(phase, p_fail, p_comp), done)
        ran.append(orchestrator.skill if not orchestrator.finished else orchestrator.mode)
    return ran


def _orchestrator(graph=GRAPH, k=1, n=1):
    return graph_lib.Orchestrator(graph, AlarmState({"threshold": 0.5, "k": k, "n": n}))


def test_edges_follow_the_monitor_with_confirmation():
    ran = _play(_orchestrator(), [
        ("reach", 0, 0, False), ("pick", 0, 0, False),          # one step of 'pick' is not enough
        ("reach", 0, 0, False), ("pick", 0, 0, False), ("pick", 0, 0, False),
        ("place", 0, 0, False), ("place", 0, 0, False),           # a forward jump over transport
        ("place", 0, 0.9, False), ("reach", 0, 0.2, False),       # completion needs 2 steps in a row
        ("place", 0, 0.9, True), ("place", 0, 0.95, True)])
    assert ran == ["reach", "reach", "reach", "reach", "grasp", "grasp", "place", "place", "place", "place",
                   graph_lib.DONE]


def test_the_calibrated_completion_rule_ends_the_trial_only_after_its_steps_in_a_row():
    import dataclasses

    graph = dataclasses.replace(GRAPH, completion_threshold=0.8, completion_steps=3)
    script = [("reach", 0, 0.9, False), ("reach", 0, 0.9, False), ("reach", 0, 0.7, False),   # 0.7 < 0.8
              ("reach", 0, 0.85, False), ("reach", 0, 0.95, False), ("reach", 0, 0.81, False)]
    declared = _orchestrator(graph)
    assert _play(declared, script) == ["reach"] * 5 + [graph_lib.DONE]
    assert declared.declared_complete
    assert _play(_orchestrator(), script[:2]) == ["reach", graph_lib.DONE]   # the graph's own: 0.5, twice
    with pytest.raises(ValueError, match="completion_steps 0 must be >= 1"):
        dataclasses.replace(GRAPH, completion_steps=0)


def test_skill_done_does_not_advance_a_monitored_graph_and_backward_phases_are_ignored():
    orchestrator = _orchestrator()
    ran = _play(orchestrator, [("pick", 0, 0, True), ("pick", 0, 0, True), ("reach", 0, 0, True),
                               ("reach", 0, 0, True)])
    assert ran == ["reach", "grasp", "grasp", "grasp"]
    assert [event.kind for event in orchestrator.events] == ["edge"]


def test_a_finished_skill_the_monitor_never_confirms_times_out_to_the_next_node():
    graph = TaskGraph("push", (Node("reach", "reach", "back_off"), Node("push", "push", "back_off")),
                      confirm_steps=2, skill_timeout_steps=3)
    orchestrator = _orchestrator(graph)
    ran = _play(orchestrator, [
        ("reach", 0, 0, True), ("reach", 0, 0, True), ("reach", 0, 0, False),   # a gap restarts the count
        ("reach", 0, 0, True), ("reach", 0, 0, True), ("reach", 0, 0, True),    # 3 in a row: time-out
        ("push", 0, 0, True), ("reach", 0, 0, True), ("reach", 0, 0, True)])     # the last node: DONE
    assert ran == ["reach"] * 5 + ["push"] * 3 + [graph_lib.DONE]
    assert [(e.step, e.kind) for e in orchestrator.events] == [(5, "timeout"), (8, "done")]
    assert "did not confirm completion" in orchestrator.events[-1].detail
    assert not orchestrator.declared_complete   # DONE by the time-out: the monitor declared nothing

    confirmed = _orchestrator(graph)  # the monitor's edge comes first: no time-out
    assert _play(confirmed, [("reach", 0, 0, True), ("push", 0, 0, True), ("push", 0, 0, True)]) == [
        "reach", "reach", "push"]
    assert [e.kind for e in confirmed.events] == ["edge"]
    with pytest.raises(ValueError, match="skill_timeout_steps -1 must be >= 0"):
        TaskGraph("push", graph.nodes, skill_timeout_steps=-1)


def test_a_chain_through_without_confirmed_completion_raises_the_completion_alarm():
    import dataclasses

    graph = TaskGraph("push", (Node("reach", "reach", "back_off"), Node("push", "push", "back_off")),
                      confirm_steps=1, skill_timeout_steps=2, alarm_unconfirmed_completion=True, max_recoveries=1)
    orchestrator = _orchestrator(graph)
    ran = _play(orchestrator, [
        ("reach", 0, 0, False), ("push", 0, 0, False), ("push", 0, 0, True),
        ("push", 0, 0.1, True),                       # the last skill finished 2 steps ago: alarm, back off
        ("reach", 0, 0.1, True),                      # back-off done, the monitor reports reach: resume there
        ("push", 0, 0, False), ("push", 0, 0, True), ("push", 0, 0, True)])   # again: retries spent
    assert ran == ["reach", "push", "push", "back_off", "reach", "push", "push", graph_lib.ABORTED]
    assert [(e.step, e.kind, e.raised_by) for e in orchestrator.events if e.kind in ("alarm", "give_up")] == [
        (3, "alarm", "completion"), (7, "alarm", "completion"), (7, "give_up", "")]
    assert not orchestrator.declared_complete
    confirmed = _orchestrator(graph)   # the monitor confirms in time: DONE, no alarm
    assert _play(confirmed, [("push", 0, 0, True), ("push", 0, 0.9, True), ("push", 0, 0.9, True)])[-1] == \
        graph_lib.DONE
    assert confirmed.declared_complete and not [e for e in confirmed.events if e.kind == "alarm"]
    with pytest.raises(ValueError, match="alarm_unconfirmed_completion needs skill_timeout_steps > 0"):
        dataclasses.replace(graph, skill_timeout_steps=0)


def test_drop_backs_off_then_regrasps_and_resumes_where_the_monitor_says():
    orchestrator = _orchestrator()
    ran = _play(orchestrator, [
        ("pick", 0, 0, False), ("pick", 0, 0, False), ("transport", 0, 0, False), ("transport", 0, 0, False),
        ("transport", 0.9, 0, False),                      # alarm while the object still looks held
        ("transport", 0.9, 0, False), ("reach", 0.9, 0, True),   # back_off done: now the object is lost
        ("reach", 0.9, 0, False), ("reach", 0.9, 0, True),       # regrasp done
        ("reach", 0.9, 0, False),                          # still alarming: no second recovery ...
        ("pick", 0.1, 0, False), ("pick", 0.1, 0, False)])  # ... the alarm clears, edges resume
    assert ran == ["reach", "grasp", "grasp", "transport", "back_off", "back_off", "regrasp", "regrasp", "reach",
                   "reach", "reach", "grasp"]
    kinds = [(event.step, event.kind) for event in orchestrator.events]
    assert (4, "alarm") in kinds and (6, "recovery") in kinds and (8, "resume") in kinds
    assert orchestrator.recoveries == 1


def test_a_phase_progress_alarm_regrasps_after_a_drop_and_is_rebased_on_resume():
    """p_fail never alarms here: the drop is seen as the phase going back (transport -> reach for
    2 steps). After the regrasp the graph resumes at reach; the rebased alarm stays quiet while
    the task goes through reach and pick again. Without the rebase the old bar (transport) would
    raise a second, false alarm as soon as the graph re-arms (``rearm_steps`` after the resume)."""
    ranks = {"reach": 0.0, "pick": 0.3, "transport": 0.6, "place": 0.9}
    point = {"threshold": 0.99, "k": 1, "n": 1,
             "progress": {"regress_steps": 2, "hold_steps": 2, "phase_ranks": {"pick place": ranks}}}
    script = [("pick", 0, 0, False), ("pick", 0, 0, False), ("transport", 0, 0, False), ("transport", 0, 0, False),
              ("reach", 0, 0, False), ("reach", 0, 0, False),     # back for 2 steps: the alarm, object lost
              ("reach", 0, 0, False), ("reach", 0, 0, True)]      # regrasp done: resume at reach (step 7)
    script += [("reach", 0, 0, False)] * 14 + [("pick", 0, 0, False), ("pick", 0, 0, False)]
    orchestrator = graph_lib.Orchestrator(GRAPH, AlarmState(point, instruction="pick place"))
    ran = _play(orchestrator, script)
    assert ran[:8] == ["reach", "grasp", "grasp", "transport", "transport", "regrasp", "regrasp", "reach"]
    assert ran[-1] == "grasp" and set(ran[8:-1]) == {"reach"}
    assert [(e.step, e.kind) for e in orchestrator.events] == [(1, "edge"), (3, "edge"), (5, "alarm"), (5, "recovery"),
                                                               (7, "resume"), (23, "edge")]
    not_rebased = AlarmState(point, instruction="pick place")
    not_rebased.rebase = lambda: None
    orchestrator = graph_lib.Orchestrator(GRAPH, not_rebased)
    _play(orchestrator, script)
    assert (7 + GRAPH.rearm_steps + 1, "alarm") in [(e.step, e.kind) for e in orchestrator.events]


def test_alarm_with_the_object_already_lost_regrasps_directly_and_stall_resumes_in_place():
    orchestrator = _orchestrator()
    _play(orchestrator, [("transport", 0, 0, False), ("transport", 0, 0, False)])
    assert orchestrator.skill == "transport"
    ran = _play(orchestrator, [("pick", 0.8, 0, False)])
    assert ran == ["regrasp"]
    stalled = _orchestrator()
    ran = _play(stalled, [("transport", 0, 0, False), ("transport", 0, 0, False), ("transport", 0.7, 0, False),
                          ("transport", 0.7, 0, True), ("transport", 0.2, 0, False)])
    assert ran == ["reach", "transport", "back_off", "transport", "transport"]
    assert stalled.events[-1].kind == "resume" and stalled.node == 2


def test_debounced_alarm_and_retry_limit():
    orchestrator = _orchestrator(k=2, n=3)
    alarm_then_clear = [("reach", 0.9, 0, False), ("reach", 0.0, 0, False), ("reach", 0.9, 0, False),
                        ("reach", 0.0, 0, True)]          # 2 of 3 -> alarm at the 3rd step, back_off done
    clear = [("reach", 0.0, 0, False)] * 3
    ran = _play(orchestrator, alarm_then_clear + clear + alarm_then_clear + clear + alarm_then_clear[:3])
    assert ran[:4] == ["reach", "reach", "back_off", "reach"]
    assert orchestrator.mode == graph_lib.ABORTED and orchestrator.recoveries == 2
    assert [event.kind for event in orchestrator.events].count("alarm") == 3
    assert orchestrator.events[-1].kind == "give_up"


def test_a_persisting_alarm_retries_after_rearm_steps():
    graph = TaskGraph("push", (Node("reach", "reach", "back_off"), Node("push", "push", "back_off")),
                      max_recoveries=3, rearm_steps=3)
    orchestrator = _orchestrator(graph)
    ran = _play(orchestrator, [("push", 0.9, 0, False), ("push", 0.9, 0, True)] + [("push", 0.9, 0, False)] * 4)
    assert ran == ["back_off", "push", "push", "push", "push", "back_off"]
    assert orchestrator.recoveries == 2


def test_a_persisting_alarm_waits_to_clear_without_rearm_steps():
    """rearm_steps=None: an alarm that persists after the resume never re-fires; one that clears
    and rises again does."""
    graph = TaskGraph("push", (Node("reach", "reach", "back_off"), Node("push", "push", "back_off")),
                      max_recoveries=3, rearm_steps=None)
    orchestrator = _orchestrator(graph)
    ran = _play(orchestrator, [("push", 0.9, 0, False), ("push", 0.9, 0, True)] + [("push", 0.9, 0, False)] * 12
                + [("push", 0.1, 0, False), ("push", 0.9, 0, False)])
    assert ran == ["back_off"] + ["push"] * 14 + ["back_off"]
    assert orchestrator.recoveries == 2


def test_the_rearm_hold_keeps_the_alarm_disarmed_after_a_resume_then_waits_for_it_to_clear():
    """rearm_hold_steps=4: an alarm that clears and rises within 4 steps of the resume is ignored;
    one that persists past the hold still needs to clear first (rearm_steps=None); after it clears
    a new alarm fires. The trial's first alarm is not held."""
    graph = TaskGraph("push", (Node("reach", "reach", "back_off"), Node("push", "push", "back_off")),
                      max_recoveries=3, rearm_steps=None, rearm_hold_steps=4)
    recovered = [("push", 0.9, 0, False), ("push", 0.9, 0, True)]      # alarm, back off, resume
    held = _play(_orchestrator(graph), recovered + [("push", 0.1, 0, False), ("push", 0.9, 0, False),
                                                    ("push", 0.1, 0, False), ("push", 0.9, 0, False),
                                                    ("push", 0.9, 0, False), ("push", 0.9, 0, False)])
    assert held == ["back_off"] + ["push"] * 7                        # cleared twice inside the hold
    after = _orchestrator(graph)
    ran = _play(after, recovered + [("push", 0.1, 0, False)] * 4 + [("push", 0.1, 0, False), ("push", 0.9, 0, False)])
    assert ran == ["back_off"] + ["push"] * 6 + ["back_off"]          # cleared at hold + 1, then fires
    assert after.recoveries == 2
    with pytest.raises(ValueError, match="rearm_hold_steps -1 must be >= 0"):
        dataclasses.replace(graph, rearm_hold_steps=-1)


def test_open_loop_advances_on_skill_done_only():
    orchestrator = graph_lib.Orchestrator(GRAPH, None)
    for step, done in enumerate([False, True, False, True, True, False, True]):
        orchestrator.update(step, None, done)
    assert orchestrator.mode == graph_lib.DONE
    assert [event.kind for event in orchestrator.events] == ["edge", "edge", "edge", "done"]
    with pytest.raises(ValueError, match="open loop"):
        graph_lib.Orchestrator(GRAPH, None).update(0, Prediction("reach", 0, 0), False)


def test_graph_checks_its_phases():
    with pytest.raises(ValueError, match="distinct"):
        TaskGraph("x", (Node("a", "reach", "back_off"), Node("b", "reach", "back_off")))
    with pytest.raises(ValueError, match="distinct"):
        TaskGraph("x", (Node("a", "handover", "back_off"),))
    assert GRAPH.recovery_for(2, "pick") == "regrasp" and GRAPH.recovery_for(2, "transport") == "back_off"
    assert GRAPH.recovery_for(0, "none") == "back_off"


# --------------------------------------------------------------------------------- scoring


def test_scoring_events_detection_false_triggers_recovery():
    truth = [0, 0, 1, 1, 0, 1, 1, 1, 0, 0, 0, 1, 1]
    assert scoring.failure_runs(truth, merge_gap=2) == [(2, 8), (11, 13)]
    assert scoring.failure_runs(truth, merge_gap=1) == [(2, 4), (5, 8), (11, 13)]
    score = scoring.score_trial(truth, alarms=[1, 9, 12], success=False, early_tolerance=1)
    assert [(e.start, e.end, e.detected_at, e.recovered) for e in score.events] == [(2, 8, 1, True),
                                                                                      (11, 13, 12, False)]
    assert score.false_alarms == (9,)
    recovered = scoring.score_trial([0, 1, 1, 0, 0], alarms=[2], success=True)
    assert recovered.events[0].recovered and recovered.false_alarms == ()
    row = scoring.table_row([score, recovered, scoring.score_trial([0, 0], [], True, declared_complete=True)])
    # delays: event (2, 8) alarmed at 1, early: 0; (11, 13) at 12: 1; the recovered trial's (1, 3) at 2: 1
    assert row == {"failure_events": 3, "failures_detected": 3, "false_recovery_triggers": 1, "recovery_success": 2,
                   "task_completion": 2, "false_completions": 0, "trials": 3, "median_detection_delay": 1.0}
    assert scoring.table_row([scoring.score_trial([0, 1], [], False)])["median_detection_delay"] is None
    # The monitor declared done where the simulator says not: a false completion (a time-out's DONE is none).
    unseen = scoring.score_trial([0, 1, 1], [], False, declared_complete=True)
    timed_out = scoring.score_trial([0, 1, 1], [], False)
    assert scoring.table_row([unseen, timed_out, score])["false_completions"] == 1
    summary = scoring.latency_summary([1.0, 2.0, 3.0, 5.0], 25.0)
    assert summary == {"latency_p50_ms": 2.5, "latency_p95_ms": 4.7, "control_period_ms": 25.0}
    text = scoring.table_markdown({"open_loop": row, "rmjax": {**row, **summary}})
    assert "3/3 (100.0%)" in text and "2.5 / 4.7 ms" in text and "| Task completion | 2/3 (66.7%) |" in text
    assert "| False completions (declared done by the monitor, not completed) | 0 | 0 |" in text
    assert "| Detection delay, median (control steps) | 1 | 1 |" in text


def test_shadow_trials_are_cut_into_calibration_episodes_at_their_events():
    p_fail = [i / 20 for i in range(14)]
    score = scoring.score_trial([0, 0, 0, 0, 1, 1, 1, 0, 0, 0, 1, 1, 0, 0], alarms=[], success=False)
    assert [(e.start, e.end) for e in score.events] == [(4, 7), (10, 12)]
    episodes = scoring.shadow_episodes(p_fail, score, "push/03", early_tolerance=2)
    pieces = [(e.episode_id, e.p_fail.tolist(), e.true_fail.tolist(), e.is_nominal) for e in episodes]
    # Before each event's window [start - 2, end): nominal; the event from the previous end, failed
    # from its window; after the last event: nominal again.
    assert pieces == [
        ("push/03/nominal0", p_fail[0:2], [0, 0], True),
        ("push/03/event0", p_fail[0:7], [0, 0, 1, 1, 1, 1, 1], False),
        ("push/03/nominal1", p_fail[7:8], [0], True),
        ("push/03/event1", p_fail[7:12], [0, 1, 1, 1, 1], False),
        ("push/03/nominal2", p_fail[12:14], [0, 0], True)]
    early = scoring.score_trial([0, 1, 1], alarms=[], success=False)
    assert [(e.episode_id, e.true_fail.tolist()) for e in scoring.shadow_episodes([0.1] * 3, early, "a")] == \
        [("a/event0", [1, 1, 1])]
    assert [e.is_nominal for e in scoring.shadow_episodes([0.1] * 3, scoring.score_trial([0] * 3, [], True))] == [True]
    with pytest.raises(ValueError, match=r"event \[4, 7\) is outside its 5 steps"):
        scoring.shadow_episodes(p_fail[:5], score, "push/03")


def test_shadow_calibration_cuts_phases_and_frame_changes_and_can_choose_the_stillness_alarm():
    """Shadow records with the monitor's phases and frame changes: the pieces carry them (and the
    task's instruction), and stalls that p_fail does not see (frames unchanged from the event's
    start) are caught by the stillness alarm chosen on those trials."""

    from data_pipelines.metaworld import table2
    from data_pipelines.metaworld.tasks import get_task
    from rmjax.data.schema import PHASE_TO_INDEX

    records = []
    for i in range(12):   # nominal: moving frames, p_fail 0.2 with a spike
        records.append({"trial": f"push/n{i}", "task": "push", "p_fail": [0.2, 0.6] + [0.2] * 10, "events": [],
                        "false_alarms": [], "success": True, "phase": ["reach"] * 6 + ["push"] * 6,
                        "frame_change": [None] + [3.0] * 11})
    for i in range(6):    # a jam from step 6 to the end: frames still, p_fail low
        records.append({"trial": f"push/s{i}", "task": "push", "p_fail": [0.1] * 12,
                        "events": [{"start": 6, "end": 12, "detected_at": None, "recovered": False}],
                        "false_alarms": [], "success": False, "phase": ["reach"] * 6 + ["push"] * 6,
                        "frame_change": [None] + [3.0] * 5 + [0.0] * 6})
    episodes = table2.shadow_calibration_episodes(records)
    stall = [e for e in episodes if e.episode_id == "push/s0/event0"][0]
    assert stall.instruction == get_task("push").instruction
    assert stall.pred_phase.tolist() == [PHASE_TO_INDEX["reach"]] * 6 + [PHASE_TO_INDEX["push"]] * 6
    assert stall.frame_change[0] == math.inf and stall.frame_change[6:].tolist() == [0.0] * 6
    nominal_piece = [e for e in episodes if e.episode_id == "push/s0/nominal0"][0]
    assert len(nominal_piece.p_fail) == 4 and nominal_piece.is_nominal          # before the window (start - 2)
    assert table2.graph_phase_ranks(["push"])[get_task("push").instruction]["reach"] == 0.0
    point = table2.shadow_operating_point(records, 0.1, {})
    assert point["stillness"] == {"still_steps": 3, "tolerance": 0.5}
    assert point["validation"]["failure_detection_recall"] == 100.0
    assert point["validation"]["false_alarms_per_nominal_episode"] == 0.0
    # Records of before the phase / frame-change fields: the p_fail rule alone.
    bare = [{key: value for key, value in record.items() if key not in ("phase", "frame_change")} for record in records]
    old = table2.shadow_operating_point(bare, 0.1, {})
    assert "stillness" not in old and "progress" not in old and old["validation"]["failure_detection_recall"] == 0.0


def test_the_alarm_gets_no_frame_change_while_the_skill_holds_the_arm():
    """A finished skill holds the arm while the graph waits for the monitor: still frames then do
    not count towards a stillness alarm (the count restarts), while the skill runs they do."""
    point = {"threshold": 0.99, "k": 1, "n": 1, "stillness": {"still_steps": 3, "tolerance": 0.5}}
    held = graph_lib.Orchestrator(GRAPH, AlarmState(point))
    for step in range(8):                                   # still frames, the reach skill finished
        held.update(step, Prediction("reach", 0.0, 0.0, frame_change=None if step == 0 else 0.0), True)
    assert held.frame_changes_seen == [None] * 8 and not [e for e in held.events if e.kind == "alarm"]
    running = graph_lib.Orchestrator(GRAPH, AlarmState(point))
    for step in range(4):                                   # the same frames, the skill still running
        running.update(step, Prediction("reach", 0.0, 0.0, frame_change=None if step == 0 else 0.0), False)
    assert running.frame_changes_seen == [None, 0.0, 0.0, 0.0]
    assert [(e.step, e.kind) for e in running.events][:2] == [(3, "alarm"), (3, "recovery")]


def test_the_motion_gate_passes_still_frames_only_where_the_arm_was_asked_to_move():
    """Still frames behind a command below ``still_min_command`` (a converged controller) do not
    count towards the stillness alarm; behind a larger one (a jam) they do; no command known
    (the first step) passes the frame change on."""
    import dataclasses

    assert graph_lib.motion_gate(0.0, False, 0.05, 0.2) is None
    assert graph_lib.motion_gate(0.0, False, 0.2, 0.2) == 0.0           # at the gate: asked to move
    assert graph_lib.motion_gate(0.0, True, 0.9, 0.2) is None            # the skill holds the arm
    assert graph_lib.motion_gate(3.0, False, None, 0.2) == 3.0
    assert graph_lib.motion_gate(0.0, False, 0.0, 0.0) is None           # no command at all: not asked
    assert graph_lib.motion_gate(0.0, False, 0.01, 0.0) == 0.0           # gate 0: any command counts
    point = {"threshold": 0.99, "k": 1, "n": 1, "stillness": {"still_steps": 3, "tolerance": 0.5}}
    graph = dataclasses.replace(GRAPH, still_min_command=0.2)
    runs = {}
    for name, command in (("converged", 0.05), ("jammed", 0.8)):
        orchestrator = graph_lib.Orchestrator(graph, AlarmState(point))
        for step in range(5):
            orchestrator.update(step, Prediction("reach", 0.0, 0.0, frame_change=None if step == 0 else 0.0), False,
                                None if step == 0 else command)
        runs[name] = orchestrator
    assert runs["converged"].frame_changes_seen == [None] * 5 and not runs["converged"].events
    assert runs["jammed"].frame_changes_seen == [None] + [0.0] * 4
    assert [(e.step, e.kind, e.raised_by) for e in runs["jammed"].events][0] == (3, "alarm", "stillness")
    with pytest.raises(ValueError, match="still_min_command -0.1 must be >= 0"):
        dataclasses.replace(GRAPH, still_min_command=-0.1)


def test_shadow_calibration_chooses_the_motion_gate_that_keeps_nominal_pauses_out():
    """Nominal shadow trials pause with still frames behind small commands (a converged
    controller); stalls freeze the frames behind large ones. Without a gate the stillness alarm
    fires on every pause (infeasible); the smallest gate above the pauses' commands catches
    every stall with no false alarm, and is what the point records."""
    from data_pipelines.metaworld import table2

    records = []
    for i in range(12):   # nominal: a 9-step pause (longer than a stall) behind commands of 0.15
        records.append({"trial": f"push/n{i}", "task": "push", "p_fail": [0.2] * 14, "events": [],
                        "false_alarms": [], "success": True, "phase": ["reach"] * 14,
                        "frame_change": [None] + [3.0] * 3 + [0.0] * 9 + [3.0],
                        "commanded": [None] + [1.0] * 2 + [0.15] * 10 + [1.0]})
    for i in range(6):    # a jam from step 6: frames still behind commands of 0.9
        records.append({"trial": f"push/s{i}", "task": "push", "p_fail": [0.1] * 14,
                        "events": [{"start": 6, "end": 14, "detected_at": None, "recovered": False}],
                        "false_alarms": [], "success": False, "phase": ["reach"] * 14,
                        "frame_change": [None] + [3.0] * 5 + [0.0] * 8, "commanded": [None] + [1.0] * 5 + [0.9] * 8})
    point = table2.shadow_operating_point(records, 0.1, {}, command_grid=(0.0, 0.1, 0.2, 0.5))
    assert point["stillness"] == {"still_steps": 3, "tolerance": 0.5, "min_command": 0.2}
    assert point["validation"]["failure_detection_recall"] == 100.0
    assert point["validation"]["false_alarms_per_nominal_episode"] == 0.0
    by_gate = {gate["min_command"]: gate for gate in point["motion_gates"]}
    assert by_gate[0.0]["stillness"] is None and by_gate[0.0]["failure_detection_recall"] == 0.0
    assert by_gate[0.1]["stillness"] is None and by_gate[0.5]["stillness"]["still_steps"] == 3
    gated = table2.shadow_calibration_episodes(records, 0.2)
    assert [e.frame_change.tolist() for e in gated if e.episode_id == "push/n0/nominal0"][0][4:13] == [math.inf] * 9
    bare = [{key: value for key, value in record.items() if key != "commanded"} for record in records]
    assert "motion_gates" not in table2.shadow_operating_point(bare, 0.1, {})
    with pytest.raises(ValueError, match="shadow trial push/n0 has no command per step"):
        table2.shadow_calibration_episodes(bare, 0.2)
    # Records of a run whose alarm acted with gate 0.2 (``acting_records``): only gates at least as
    # strict can be scored on their frame changes.
    acting = [dict(record, still_gate=0.2) for record in records]
    strict = table2.shadow_operating_point(acting, 0.1, {}, command_grid=(0.0, 0.1, 0.2, 0.5))
    assert [gate["min_command"] for gate in strict["motion_gates"]] == [0.2, 0.5]
    assert strict["stillness"]["min_command"] == 0.2
    with pytest.raises(ValueError, match="ran with motion gate 0.2: its frame changes cannot be scored under the "
                                         "weaker gate 0.1"):
        table2.shadow_calibration_episodes(acting, 0.1)


def test_acting_records_carry_the_gate_their_alarm_ran_with(tmp_path):
    """Another run's trials.jsonl: its rmjax-row records, each with the motion gate of its task's
    alarm (one point, or one per task); a journal without rmjax-row phases is refused; a point
    chosen on acting trials of a seed is not tested on that seed."""
    import json

    from absl import app

    from data_pipelines.metaworld import table2
    from launch.closed_loop import check_not_calibrated_on

    def journal(name, alarm, rows=("rmjax",), fields=True):
        path = tmp_path / name
        lines = [{"settings": {"seed": 2, "operating_point": alarm}}]
        lines += [{"row": row, "trial": f"{task}/00", "seed": 7, "task": task,
                   **({"phase": ["reach"], "frame_change": [None]} if fields else {})}
                  for row in rows for task in ("push", "pick-place")]
        path.write_text("\n".join(json.dumps(line) for line in lines) + "\n")
        return path

    still = {"still_steps": 3, "tolerance": 1.0}
    per_task = {"push": {"threshold": 0.9, "k": 1, "n": 1, "stillness": dict(still, min_command=0.5)},
                "pick-place": {"threshold": 0.5, "k": 1, "n": 1, "stillness": None}}
    records, settings = table2.acting_records(journal("per_task.jsonl", per_task, rows=("rmjax", "oracle")))
    assert settings["seed"] == 2 and {r["task"]: r["still_gate"] for r in records} == {"push": 0.5, "pick-place": 0.0}
    one = {"threshold": 0.9, "k": 1, "n": 1, "regress_steps": None, "stillness": dict(still, min_command=0.3)}
    records, _ = table2.acting_records(journal("one.jsonl", one))
    assert [r["still_gate"] for r in records] == [0.3, 0.3]
    with pytest.raises(ValueError, match="holds no rmjax-row trials with the monitor's phases"):
        table2.acting_records(journal("open.jsonl", one, rows=("open_loop",)))
    with pytest.raises(ValueError, match="no trials journal"):
        table2.acting_records(tmp_path / "missing.jsonl")
    point = {"chosen_on": table2.SHADOW_TRIALS, "closed_loop": {"seed": 1, "acting_trials": [{"seed": 2}]}}
    with pytest.raises(app.UsageError, match="seed=2"):
        check_not_calibrated_on(point, 2, "CAL/operating_point.json")
    check_not_calibrated_on(point, 0, "CAL/operating_point.json")


def _p_fail_records(task: str, nominal_peak: float, failure_level: float) -> list[dict]:
    """Shadow records of ``task``: 12 nominal trials at p_fail 0.1 with a rise to ``nominal_peak``
    for 4 steps (longer than any debounce of the grid), 6 failing from step 6 with p_fail
    ``failure_level`` there."""
    records = [{"trial": f"{task}/n{i}", "task": task, "p_fail": [0.1] + [nominal_peak] * 4 + [0.1] * 7, "events": [],
                "false_alarms": [], "success": True} for i in range(12)]
    records += [{"trial": f"{task}/f{i}", "task": task, "p_fail": [0.1] * 6 + [failure_level] * 6,
                 "events": [{"start": 6, "end": 12, "detected_at": None, "recovered": False}],
                 "false_alarms": [], "success": False} for i in range(6)]
    return records


def test_the_completion_rule_is_chosen_on_shadow_trials_that_never_declared_completion():
    from data_pipelines.metaworld import table2

    def record(index, failed):
        # Completed trials: p_comp 0.3 until the success at step 6, then 0.95. Failed ones never
        # complete, and their p_comp reaches 0.8 at the end of the chain (the loop's false completion).
        p_comp = [0.3] * 6 + ([0.8] * 4 if failed else [0.95] * 4)
        return {"trial": f"push/{index:02d}", "task": "push", "failure_type": "drop" if failed else "none",
                "p_comp": p_comp, "completed": [0] * 10 if failed else [0] * 6 + [1] * 4}

    records = [record(i, failed=i % 3 == 0) for i in range(30)]
    rule = table2.shadow_completion_rule(records, 0.05, {"seed": 1, "tasks": ["push"]})
    assert 0.8 < rule["threshold"] <= 0.95 and rule["chosen_on"] == table2.SHADOW_TRIALS
    assert rule["validation"]["completion_recall"] == 100.0 and rule["validation"]["premature_per_episode"] == 0.0
    assert rule["closed_loop"]["trials"] == 30 and rule["closed_loop"]["seed"] == 1
    with pytest.raises(ValueError, match="missing in push/00"):
        table2.shadow_completion_rule([dict(records[0], completed=[])] + records[1:], 0.05, {})


def test_per_task_shadow_calibration_gives_each_task_its_own_threshold():
    """push's nominal trials spike to 0.6 and its failures reach 0.7; pick-place's failures reach
    only 0.4 with nominal trials at 0.1. One point for both must sit above 0.6 and misses every
    pick-place failure; one point per task catches all of them, with no false alarm, and the
    file's pooled detection is that of each task's point on its own pieces."""
    from data_pipelines.metaworld import table2

    records = _p_fail_records("push", 0.6, 0.7) + _p_fail_records("pick-place", 0.1, 0.4)
    settings = {"seed": 1, "tasks": ["push", "pick-place"]}
    shared = table2.shadow_operating_point(records, 0.1, settings)
    assert shared["threshold"] > 0.6 and shared["validation"]["failure_detection_recall"] == 50.0
    point = table2.shadow_operating_points_per_task(records, 0.1, settings)
    assert sorted(point["per_task"]) == ["pick-place", "push"]
    assert 0.6 < point["per_task"]["push"]["threshold"] <= 0.7
    assert 0.1 < point["per_task"]["pick-place"]["threshold"] <= 0.4
    # Detected at the event's start, 2 steps after the piece's onset (the early tolerance).
    assert point["validation"] == {"failure_detection_recall": 100.0, "failure_detection_delay": 2.0,
                                   "false_alarms_per_nominal_episode": 0.0, "false_alarm_episode_rate": 0.0}
    assert point["num_failure_episodes"] == 12 and point["num_nominal_episodes"] == 36   # 24 trials + 12 prefixes
    assert point["chosen_on"] == table2.SHADOW_TRIALS and point["closed_loop"]["seed"] == 1
    by_task = table2.task_points(point, ["push", "pick-place"], "CAL")
    assert by_task["push"] is point["per_task"]["push"]
    assert table2.task_points(shared, ["push", "pick-place"]) == {"push": shared, "pick-place": shared}
    with pytest.raises(ValueError, match=r"CAL: per_task holds no operating point for \['button-press-topdown'\]"):
        table2.task_points(point, ["push", "button-press-topdown"], "CAL")
    broken = {"per_task": {"push": {"k": 1, "n": 1}}}
    with pytest.raises(ValueError, match=r"CAL: per_task.push: lacks \['threshold'\]"):
        table2.task_points(broken, ["push"], "CAL")
    with pytest.raises(ValueError, match="no shadow trials played"):
        table2.shadow_operating_points_per_task([], 0.1, settings)


def test_a_per_task_point_gives_each_task_its_alarm_and_motion_gate(tmp_path, monkeypatch):
    """launch.closed_loop with a file of one point per task: table2.json records each task's rule
    and every trial of a task runs with that task's alarm and motion gate."""

    from data_pipelines.metaworld import closed_loop, table2
    from launch.closed_loop import alarm_settings

    still = {"still_steps": 3, "tolerance": 1.0}
    point = {"per_task": {"push": {"threshold": 0.9, "k": 2, "n": 2, "stillness": dict(still, min_command=0.5)},
                          "pick-place": {"threshold": 0.4, "k": 1, "n": 1}}}
    by_task = table2.task_points(point, ["pick-place", "push"])
    assert alarm_settings(point, by_task) == {
        "pick-place": {"threshold": 0.4, "k": 1, "n": 1, "regress_steps": None, "stillness": None},
        "push": {"threshold": 0.9, "k": 2, "n": 2, "regress_steps": None, "stillness": dict(still, min_command=0.5)}}
    single = {"threshold": 0.4, "k": 1, "n": 1}
    assert alarm_settings(single, table2.task_points(single, ["push"]))["threshold"] == 0.4
    seen = []

    def trial(world, setup, row, monitor, alarm, *, film, truth_stride, completion=None,
              fresh_window_on_resume=False, still_min_command=0.0, completion_alarm=False,
              rearm_when_cleared=False, rearm_hold_steps=0):
        seen.append((setup.task, alarm.rule.threshold, still_min_command))
        return closed_loop.Trial(setup, row, 2, np.zeros(2, int), np.zeros(2, int),
                                 [Prediction("reach", 0.0, 0.0, latency_ms=1.0)] * 2, ["reach"] * 2, [],
                                 success=True, fault_onset=None, outcome="done", seconds=0.0,
                                 frame_changes_seen=[None, None], commanded=[None, None])

    monkeypatch.setattr(closed_loop, "run_trial", trial)
    table2.run_table(closed_loop.plan_trials(("pick-place", "push"), 1), ("rmjax",), lambda task, cameras: None,
                     monitor=object(), make_alarm=lambda task, row: AlarmState(by_task[task]), out_dir=str(tmp_path),
                     settings={"control_period_ms": 25.0}, log=lambda line: None,
                     still_min_command={task: calibration.motion_gate(p) for task, p in by_task.items()})
    assert seen == [("pick-place", 0.4, 0.0), ("push", 0.9, 0.5)]


# ------------------------------------------------------------------ bundle refusal, real trial


SIM_CAMERAS = ("corner4", "behindGripper")


def test_mismatched_monitor_is_refused_naming_the_mismatch():
    spec = monitors.MonitorSpec(("front", "wrist"), (32, 32), ("none", "reach", "pick", "transport"))
    phases = {"pick-place": GRAPH.phases}
    with pytest.raises(monitors.IncompatibleMonitor) as error:
        monitors.check_compatible(spec, SIM_CAMERAS, (64, 64), phases, source="bundle B")
    message = str(error.value)
    assert "bundle B" in message and "cameras ['front', 'wrist']" in message and "image size [32, 32]" in message
    assert "['place']" in message
    good = monitors.MonitorSpec(SIM_CAMERAS[::-1], (64, 64), ("none", "reach", "pick", "transport", "place"))
    monitors.check_compatible(good, SIM_CAMERAS, (64, 64), phases)


@pytest.fixture(scope="module")
def metaworld_bundle(tmp_path_factory):
    from tiny_monitor import export_tiny_bundle, tiny_monitor
    from rmjax.serve.bundle import load_bundle

    path = export_tiny_bundle(str(tmp_path_factory.mktemp("bundle") / "b"),
                              tiny_monitor(cameras=SIM_CAMERAS, image_size=32))
    return load_bundle(path)


def test_real_trial_on_a_tiny_bundle_in_process_and_over_http(metaworld_bundle):
    from data_pipelines.metaworld import closed_loop
    from data_pipelines.metaworld.tasks import get_task
    from rmjax.serve.http import make_server
    from rmjax.serve.streaming import StreamingMonitor

    local = monitors.InProcessMonitor(StreamingMonitor(metaworld_bundle))
    with pytest.raises(monitors.IncompatibleMonitor, match=r"cameras .* vs the simulator's \['corner', 'topview'\]"):
        monitors.check_compatible(local.spec, ("corner", "topview"), (32, 32), {"pick-place": GRAPH.phases})
    with pytest.raises(monitors.IncompatibleMonitor, match=r"image size \[32, 32\] vs the simulator's \[64, 64\]"):
        monitors.check_compatible(local.spec, SIM_CAMERAS, (64, 64), {"pick-place": GRAPH.phases})
    monitors.check_compatible(local.spec, SIM_CAMERAS, (32, 32), {"pick-place": GRAPH.phases})
    world = closed_loop.World(get_task("pick-place"), SIM_CAMERAS, 32, action_repeat=2)
    setup = closed_loop.TrialSetup("pick-place", 0, 7, "drop")
    rule = {"threshold": 0.99, "k": 1, "n": 1}

    def trial(monitor):
        return closed_loop.run_trial(world, setup, "rmjax", monitor, AlarmState(rule), max_steps=6, truth_stride=6)

    first = trial(local)
    # The random monitor may declare completion at once (p_comp >= 0.5 twice): the trial ends.
    assert 2 <= first.steps <= 6 and len(first.predictions) == first.steps == first.truth.shape[0]
    assert all(p.phase in metaworld_bundle.phases and 0 <= p.p_fail <= 1 and p.latency_ms > 0
               for p in first.predictions)
    assert first.truth.tolist() == [0] * first.steps    # the drop happens in transport, after step 6
    assert not first.success and (first.outcome == "done") == (first.events[-1].kind == "done")
    server = make_server(metaworld_bundle, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        remote = monitors.HTTPMonitor(server.url)
        assert remote.spec == local.spec
        second = trial(remote)
        remote.close()
    finally:
        server.shutdown()
        server.server_close()
        world.close()
    assert [(p.phase, p.p_fail, p.p_comp) for p in second.predictions] == \
        [(p.phase, p.p_fail, p.p_comp) for p in first.predictions]
    assert second.events == first.events and second.skills == first.skills


class _CountingMonitor:
    """A scripted monitor: p_fail 1 at its third step (an alarm), 0 otherwise; counts resets."""

    def __init__(self):
        self.resets, self.steps = 0, 0

    def reset(self, instruction):
        self.resets += 1

    def step(self, frames):
        self.steps += 1
        return Prediction("reach", 1.0 if self.steps == 3 else 0.0, 0.0, latency_ms=1.0)


@pytest.mark.parametrize("fresh", [False, True])
def test_the_monitor_starts_a_fresh_window_after_a_recovery_only_when_asked(fresh):
    from data_pipelines.metaworld import closed_loop
    from data_pipelines.metaworld.tasks import get_task

    world = closed_loop.World(get_task("pick-place"), SIM_CAMERAS, 32, action_repeat=2)
    monitor = _CountingMonitor()
    try:
        trial = closed_loop.run_trial(world, closed_loop.TrialSetup("pick-place", 0, 7, "none"), "rmjax", monitor,
                                      AlarmState({"threshold": 0.5, "k": 1, "n": 1}), max_steps=40, truth_stride=40,
                                      fresh_window_on_resume=fresh)
    finally:
        world.close()
    kinds = [event.kind for event in trial.events]
    assert kinds[:2] == ["alarm", "recovery"] and "resume" in kinds      # the back-off ran and ended
    assert monitor.resets == (2 if fresh else 1)


def test_the_simulator_renders_what_the_bundle_expects_unless_told_otherwise(metaworld_bundle):
    """launch.closed_loop: without --cameras / --image_size the simulator takes the bundle's
    (32 px here, not the 64 px default of bundle-less rows); explicit flags win and a mismatch is
    then refused by check_compatible."""
    from absl import app

    from launch.closed_loop import film_view, simulator_view
    from rmjax.serve.streaming import StreamingMonitor

    spec = monitors.InProcessMonitor(StreamingMonitor(metaworld_bundle)).spec
    assert simulator_view(None, None, spec) == (SIM_CAMERAS, 32)
    assert simulator_view(None, None, None) == (SIM_CAMERAS, 64)
    assert simulator_view(["corner"], 64, spec) == (("corner",), 64)
    cameras, size = simulator_view(None, 64, spec)
    with pytest.raises(monitors.IncompatibleMonitor, match=r"image size \[32, 32\] vs the simulator's \[64, 64\]"):
        monitors.check_compatible(spec, cameras, (size, size), {})
    with pytest.raises(app.UsageError, match=r"\[32, 48\] \(not square\).*--image_size"):
        simulator_view(None, None, monitors.MonitorSpec(SIM_CAMERAS, (32, 48), spec.phases))
    # The filmstrips show the first camera unless --film_camera names another simulator camera.
    assert film_view(None, cameras) == cameras[0]
    assert film_view("gripperPOV", cameras) == "gripperPOV"
    with pytest.raises(app.UsageError, match=r"--film_camera=wrist: not a simulator camera"):
        film_view("wrist", cameras)


def test_http_client_checks_its_url():
    with pytest.raises(ValueError, match="http://host:port"):
        monitors.HTTPMonitor("ftp://x")



def _scripted_trial(world, setup, row, monitor, alarm, *, film, truth_stride, completion=None,
                    fresh_window_on_resume=False, still_min_command=0.0, completion_alarm=False,
                    rearm_when_cleared=False, rearm_hold_steps=0):
    """Stands in for closed_loop.run_trial: a faulted trial fails at step 2 of 6, the monitor
    rows alarm at step 3 and recover; a nominal one completes (the rmjax row raises a false alarm,
    in pick-place once the simulator reports the task done)."""

    from data_pipelines.metaworld import closed_loop

    assert completion_alarm == (row == "rmjax")   # run_table: only the row that acts on alarms
    faulted = setup.failure_type != "none"
    truth = np.array([0, 0, 1, 1, 0, 0] if faulted and row != "open_loop" else [0, 0, 1, 1, 1, 1] if faulted
                     else [0] * 6)
    alarm_step = 3 if faulted else 1
    events = [graph_lib.Event(alarm_step, "alarm", "")] if row != "open_loop" and (faulted or row == "rmjax") else []
    predictions = [Prediction("reach", 0.0, 0.0, latency_ms=10.0 + step) if row == "rmjax" else None for step in range(6)]
    return closed_loop.Trial(setup, row, 6, truth, np.zeros(6, int), predictions, ["reach"] * 6, events,
                             success=not faulted or row != "open_loop", fault_onset=2 if faulted else None,
                             outcome="done", seconds=0.0, frame_changes_seen=[None] * 6 if row == "rmjax" else [],
                             declared_complete=row == "rmjax" and faulted,
                             completed=[step >= 1 and setup.task == "pick-place" for step in range(6)])


def test_table2_run_resumes_after_a_cut_and_refuses_other_settings(tmp_path, monkeypatch):
    import json

    from data_pipelines.metaworld import closed_loop, table2

    monkeypatch.setattr(closed_loop, "run_trial", _scripted_trial)
    setups = closed_loop.plan_trials(("pick-place", "push"), 2)     # each task: none, then a failure
    settings = {"control_period_ms": 25.0, "trials_per_task": 2}
    played = []

    def run(out, stop_after=None, settings=settings):
        def log(line):
            played.append(line)
            if stop_after is not None and len(played) == stop_after:
                raise KeyboardInterrupt  # the run is cut here
        return table2.run_table(setups, table2.ROWS, lambda task, cameras: None, monitor=object(),
                                make_alarm=lambda task, row: None, out_dir=str(out), settings=settings,
                                completion_alarm=True, log=log)

    whole = run(tmp_path / "whole")
    assert whole["rows"]["open_loop"] == {"failure_events": 2, "failures_detected": 0, "false_recovery_triggers": 0,
                                          "recovery_success": 0, "task_completion": 2, "false_completions": 0,
                                          "trials": 4, "median_detection_delay": None}
    assert whole["rows"]["rmjax"]["false_completions"] == 0          # declared done, and completed
    journal = table2.read_journal(tmp_path / "whole" / table2.TRIALS_FILE, settings)
    assert {r["trial"]: r["declared_complete"] for r in journal.values() if r["row"] == "rmjax"} == {
        "pick-place/00": False, "pick-place/01": True, "push/00": False, "push/01": True}
    # A record of before the field: the completion rule's "done" (its detail gives p_comp) says it.
    old = {"events": [], "false_alarms": [], "success": False, "orchestrator": [[5, "done", "p_comp 0.98"]]}
    assert table2.record_score(old).declared_complete
    assert not table2.record_score(dict(old, orchestrator=[[5, "done", "place finished 16 steps ago; the monitor "
                                                               "did not confirm completion (time-out)"]])).declared_complete
    assert whole["rows"]["oracle"]["failures_detected"] == 2 and whole["rows"]["oracle"]["recovery_success"] == 2
    assert whole["rows"]["rmjax"]["false_recovery_triggers"] == 2 and whole["rows"]["rmjax"]["latency_p50_ms"] == 12.5
    assert [i["trial"] for i in whole["incidents"]["rmjax"]] == ["pick-place/00", "push/00"]
    assert [i["after_success"] for i in whole["incidents"]["rmjax"]] == [True, False]
    text = (tmp_path / "whole" / "table2.md").read_text()
    assert "pick-place/00 (none) false_trigger at step 1 (simulator phase none, the task already done)" in text
    assert "false recovery triggers after the simulator had reported the task done: 1 of 2" in text
    played.clear()
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "cut", stop_after=6)                        # two trials played in every row
    cut = json.loads((tmp_path / "cut" / "table2.json").read_text())  # written after the first trial
    assert cut["planned_trials"] == 4 and {row["trials"] for row in cut["rows"].values()} == {1}
    assert "Partial run: 1 of the 4 planned trials" in (tmp_path / "cut" / "table2.md").read_text()
    assert "Partial run" not in (tmp_path / "whole" / "table2.md").read_text()
    played.clear()
    resumed = run(tmp_path / "cut")
    assert sum("played before" in line for line in played) == 6 and len(played) == 12
    assert json.loads(json.dumps(resumed)) == json.loads(json.dumps(whole))
    with pytest.raises(ValueError, match=r"other settings \(trials_per_task\)"):
        run(tmp_path / "cut", settings=dict(settings, trials_per_task=3))


def _shadow_trial(world, setup, row, monitor, alarm, *, film, truth_stride, completion=None,
                  fresh_window_on_resume=False, still_min_command=0.0, completion_alarm=False,
                  rearm_when_cleared=False, rearm_hold_steps=0):
    """Stands in for closed_loop.run_trial in the shadow row: the alarm never fires; a faulted
    trial fails from step 4 of 8 (p_fail 0.9 there, 0.1 before), a nominal one has p_fail 0.2
    with one spike to 0.6."""

    from data_pipelines.metaworld import closed_loop

    assert row == "shadow" and isinstance(alarm, graph_lib.ShadowAlarm) and alarm.update(1.0) is False
    assert not completion_alarm    # a shadow row's alarms are never acted on
    faulted = setup.failure_type != "none"
    truth = np.array([0, 0, 0, 0, 1, 1, 1, 1] if faulted else [0] * 8)
    p_fail = [0.9 if value else 0.1 for value in truth] if faulted else [0.2, 0.2, 0.6, 0.2, 0.2, 0.2, 0.2, 0.2]
    predictions = [Prediction("reach", p, 0.0, latency_ms=5.0) for p in p_fail]
    return closed_loop.Trial(setup, row, 8, truth, np.zeros(8, int), predictions, ["reach"] * 8, [],
                             success=not faulted, fault_onset=4 if faulted else None, outcome="done", seconds=0.0,
                             frame_changes_seen=[None, 3.0, 3.0, None, None, 3.0, 3.0, 3.0],
                             commanded=[None] + [1.0] * 7)


def test_shadow_row_calibrates_an_operating_point_on_its_own_trials(tmp_path, monkeypatch):
    import json

    from absl import app

    from data_pipelines.metaworld import closed_loop, table2
    from launch.closed_loop import check_not_calibrated_on
    from rmjax.evaluation import plots

    monkeypatch.setattr(closed_loop, "run_trial", _shadow_trial)
    setups = closed_loop.plan_trials(("pick-place", "push"), 12, seed=1)
    settings = {"control_period_ms": 25.0, "trials_per_task": 12, "seed": 1, "tasks": ["pick-place", "push"]}
    table = table2.run_table(setups, ("shadow",), lambda task, cameras: None, monitor=object(), make_alarm=None,
                             out_dir=str(tmp_path), settings=settings, log=lambda line: None)
    faulted = sum(setup.failure_type != "none" for setup in setups)
    assert table["rows"]["shadow"]["failure_events"] == faulted
    assert table["rows"]["shadow"]["failures_detected"] == table["rows"]["shadow"]["false_recovery_triggers"] == 0
    assert not set(table2.JOURNAL_ONLY) & set(table["trials"][0])     # kept in trials.jsonl only
    records = list(table2.read_journal(tmp_path / table2.TRIALS_FILE, settings).values())
    assert len(records) == len(setups) and records[0]["p_fail"] == [0.2, 0.2, 0.6, 0.2, 0.2, 0.2, 0.2, 0.2]
    point = table2.shadow_operating_point(records, 0.1, settings)
    # Every nominal piece stays below 0.6 (its spike) or 0.1 (the prefixes of faulted trials);
    # every failure piece reaches 0.9: the rule sits above 0.6 and detects them all at once.
    assert point["chosen_on"] == table2.SHADOW_TRIALS and 0.6 < point["threshold"] <= 0.9
    assert point["validation"]["failure_detection_recall"] == 100.0
    assert point["validation"]["false_alarms_per_nominal_episode"] == 0.0
    assert point["num_failure_episodes"] == faulted and point["num_nominal_episodes"] == len(setups)
    assert point["closed_loop"] == {"trials": len(setups), "bundle": None, "tasks": ["pick-place", "push"],
                                    "trials_per_task": 12, "seed": 1, "cameras": None, "image_size": None,
                                    "action_repeat": None}
    json.dumps(point, allow_nan=False)
    curve = calibration.detection_curve(table2.shadow_calibration_episodes(records), point["k"], point["n"])
    assert curve["failure_detection_recall"][0] == 100.0 and curve["false_alarms_per_nominal_episode"][-1] == 0.0
    png = plots.plot_detection_curve(curve, point["validation"], point, str(tmp_path / "curve.png"))
    assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no shadow trials played"):
        table2.shadow_operating_point([], 0.1, settings)
    with pytest.raises(app.UsageError, match="calibrated on the shadow trials of --seed=1"):
        check_not_calibrated_on(point, 1, "CAL/operating_point.json")
    check_not_calibrated_on(point, 0, "CAL/operating_point.json")
    check_not_calibrated_on({"threshold": 0.5, "k": 1, "n": 1, "chosen_on": "validation"}, 1, "bundle")


def test_closed_loop_takes_the_first_calibrated_completion_rule():
    from launch.closed_loop import completion_rule

    calibrated = {"threshold": 0.5, "k": 1, "n": 1, "completion": {"threshold": 0.93, "steps": 3}}
    assert completion_rule([{"threshold": 0.6, "k": 2, "n": 2}, calibrated]) == (0.93, 3)
    assert completion_rule([{"completion": {"threshold": 0.7, "steps": 1}}, calibrated]) == (0.7, 1)
    assert completion_rule([{}, {"threshold": 0.5, "k": 1, "n": 1}]) is None


class _FrameKeepingMonitor:
    """A scripted monitor that keeps the frames it is shown (p_fail 0, p_comp 0)."""

    def __init__(self):
        self.frames = []

    def reset(self, instruction):
        return None

    def step(self, frames):
        self.frames.append({camera: frame.copy() for camera, frame in frames.items()})
        return Prediction("reach", 0.0, 0.0, latency_ms=1.0)


def test_a_recorded_trial_is_a_labelled_episode_of_what_the_monitor_saw():
    """run_trial(record=True) keeps the frames the monitor was shown, the robot state and the
    command the arm received at every step; chain_episode labels them with the trial's truth
    where the frames show it, the simulator's phases and its success (kept once reached)."""
    from data_pipelines.metaworld import closed_loop
    from data_pipelines.metaworld.tasks import get_task

    world = closed_loop.World(get_task("pick-place"), SIM_CAMERAS, 32, action_repeat=2)
    monitor = _FrameKeepingMonitor()
    try:
        with pytest.raises(ValueError, match="record=True needs a World with cameras"):
            closed_loop.run_trial(closed_loop.World(get_task("pick-place")), closed_loop.TrialSetup(
                "pick-place", 0, 7, "none"), "open_loop", record=True)
        trial = closed_loop.run_trial(world, closed_loop.TrialSetup("pick-place", 0, 7, "missed_grasp"), "rmjax", monitor,
                                      AlarmState({"threshold": 2.0, "k": 1, "n": 1}), max_steps=30,
                                      truth_stride=3, record=True)
    finally:
        world.close()
    recording = trial.recording
    assert len(monitor.frames) == trial.steps == len(recording.states) == len(recording.commands) == 30
    for camera in SIM_CAMERAS:
        assert all(np.array_equal(seen[camera], kept) for seen, kept in zip(monitor.frames, recording.frames[camera]))
    episode = closed_loop.chain_episode(trial, "pick-place-chain-000")
    assert episode.images["corner4"].shape == (30, 32, 32, 3) and episode.state.shape == (30, 4)
    assert episode.action.shape == (30, 4) and np.all(np.abs(episode.action) <= 1.0)
    # failure: the truth from where the frames can show it (a latched wrong target: once the hand
    # heads off), not from where the plan became doomed
    assert np.array_equal(episode.failure, recording.visible_truth) and np.all(episode.failure <= trial.truth)
    assert episode.failure.any() and np.argmax(episode.failure) > np.argmax(trial.truth)
    assert np.array_equal(episode.phase, trial.sim_phase)
    assert np.array_equal(episode.completion, np.maximum.accumulate(np.asarray(trial.completed, np.int32)))
    assert episode.failure_type == "missed_grasp" and episode.action_repeat == 2 and not episode.success
    np.testing.assert_allclose(episode.timestamps[:3], [0.0, 0.025, 0.05])
    # the state is the robot's (hand, gripper) at each step, the command the one after its frame
    assert np.all(np.abs(np.diff(episode.state[:, :3], axis=0)).max(axis=1) < 0.05)
    # post_success_steps: the episode ends that many steps after the first success
    succeeded = dataclasses.replace(trial, completed=[False] * 10 + [True] * 20)
    cut = closed_loop.chain_episode(succeeded, "cut", post_success_steps=3)
    assert cut.num_steps == 14 and cut.images["corner4"].shape[0] == 14 and cut.completion.tolist()[9:] == [0] + [1] * 4
    assert np.array_equal(cut.failure, episode.failure[:14]) and closed_loop.chain_episode(succeeded, "all").num_steps == 30
    with pytest.raises(ValueError, match="was not recorded"):
        closed_loop.chain_episode(dataclasses.replace(trial, recording=None), "x")


def test_a_silent_monitor_holds_every_finished_skill_to_its_time_out():
    """The chain corpus's silent row: a monitor that confirms nothing moves the graph on by
    time-outs only, each finished skill held ``skill_timeout_steps`` as the monitored graph
    does, and the trial ends at the last one (the hold a monitored graph waits through for the
    completion, which the benchmark's episodes, ending 8 steps after success, do not show)."""
    from data_pipelines.metaworld import closed_loop, skills
    from data_pipelines.metaworld.tasks import get_task

    world = closed_loop.World(get_task("pick-place"), SIM_CAMERAS, 32, action_repeat=2)
    try:
        trial = closed_loop.run_trial(world, closed_loop.TrialSetup("pick-place", 0, 7, "none"), "silent",
                                      closed_loop.SilentMonitor(), graph_lib.ShadowAlarm(), record=True)
    finally:
        world.close()
    kinds = [event.kind for event in trial.events]
    assert kinds == ["timeout"] * 3 + ["done"] and "did not confirm completion" in trial.events[-1].detail
    assert trial.success and not trial.declared_complete and trial.outcome == "done"
    first_success = trial.completed.index(True)
    episode = closed_loop.chain_episode(trial, "silent", post_success_steps=skills.SKILL_TIMEOUT_STEPS)
    assert trial.steps - first_success > skills.SKILL_TIMEOUT_STEPS      # the chain held past success
    assert episode.num_steps == first_success + skills.SKILL_TIMEOUT_STEPS + 1 and episode.completion[-1] == 1
    assert not episode.failure.any()


def test_the_oracle_hold_row_holds_only_the_last_skill_of_a_success():
    """The chain corpus's oracle_hold row: the oracle's phase edges and alarms, never its
    completion, so the graph walks the chain on the truth's phases and holds the finished last
    skill of a successful trial to its time-out (the hold a monitored graph waits through while
    its monitor does not yet confirm completion), labelled done and nominal throughout."""
    from data_pipelines.metaworld import closed_loop, generate, skills
    from data_pipelines.metaworld.tasks import get_task

    world = closed_loop.World(get_task("pick-place"), SIM_CAMERAS, 32, action_repeat=2)
    try:
        setup = closed_loop.TrialSetup("pick-place", 0, 7, "none")
        held = closed_loop.run_trial(world, setup, "oracle_hold", alarm=AlarmState(generate.ORACLE_ALARM), record=True)
        oracle = closed_loop.run_trial(world, setup, "oracle", alarm=AlarmState(generate.ORACLE_ALARM))
    finally:
        world.close()
    kinds = [event.kind for event in held.events]
    assert kinds == ["edge"] * 3 + ["done"] and "did not confirm completion" in held.events[-1].detail
    assert held.success and not held.declared_complete and oracle.declared_complete
    first_success = held.completed.index(True)
    # the oracle confirms the success at once (its first completion_steps successful steps)
    assert oracle.steps == first_success + skills.GRAPHS["pick-place"].completion_steps
    assert held.steps - first_success > skills.SKILL_TIMEOUT_STEPS      # the chain held past success
    assert held.skills[:first_success] == oracle.skills[:first_success]   # the same chain up to the success
    episode = closed_loop.chain_episode(held, "held", post_success_steps=skills.SKILL_TIMEOUT_STEPS)
    assert episode.num_steps == first_success + skills.SKILL_TIMEOUT_STEPS + 1
    assert episode.completion[first_success:].all() and not episode.failure.any()
