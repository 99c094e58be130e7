"""The closed loop's Meta-World skills (issue 11): a regrasp that frees a jammed arm, a press
resumed beside the button that comes down on it. Each behaviour is checked against the same skill
without it, in the simulator, so the test fails if the behaviour stops mattering or stops working."""

from __future__ import annotations

import dataclasses

import numpy as np

from data_pipelines.metaworld import closed_loop, faults, skills
from data_pipelines.metaworld.tasks import get_task

LAYOUT_SEED = 7


def _unit(vector):
    vector = np.asarray(vector, np.float64)
    return vector / np.linalg.norm(vector)


def test_regrasp_backs_off_against_the_recent_commands_before_it_hovers():
    """Its first ``backoff_steps`` commands point against the recent commands' mean at
    ``backoff_speed`` with the gripper open, and it cannot finish during them even if it is
    already where it would hover; then it heads for the hover point above the object."""
    regrasp = skills.Regrasp()
    obs = np.zeros(39)
    obs[:3], obs[3], obs[4:7] = (0.0, 0.6, 0.12), 1.0, (0.0, 0.6, 0.02)     # hovering already, gripper open
    recent = np.array([[-0.1, 0.2, -0.3, 1.0], [-0.1, 0.1, -0.3, 1.0]])
    regrasp.start(obs, recent)
    for _ in range(regrasp.backoff_steps):
        action = regrasp.action(obs)
        np.testing.assert_allclose(action[:3], -regrasp.backoff_speed * _unit(recent[:, :3].mean(axis=0)), atol=1e-12)
        assert action[3] == -1.0 and not regrasp.finished(obs)
    far = obs.copy()
    far[:3] = (0.1, 0.6, 0.3)
    np.testing.assert_allclose(regrasp.action(far)[:3], np.clip(regrasp.gain * (np.r_[0.0, 0.6, 0.12] - far[:3]), -1, 1))
    # with no recent command the back-off is straight up
    regrasp.start(obs, np.zeros((0, 4)))
    np.testing.assert_allclose(regrasp.action(obs)[:3], [0.0, 0.0, regrasp.backoff_speed])


def _jammed_world(direction):
    """pick-place with the arm jammed once it has settled from the reset (10 control steps of no
    command); the jam's direction is ``direction``, commanded for 3 control steps (the hand must
    not move)."""
    world = closed_loop.World(get_task("pick-place"), action_repeat=2)
    plan = faults.FaultPlan("arm_stall", trigger_delay=20, actuator=faults.ACTUATOR_FREEZE_ARM)
    world.reset(LAYOUT_SEED, closed_loop.RecoverableFaults(plan, 0))
    for _ in range(10):
        world.step(np.zeros(4))
    start = world.obs[:3].copy()
    for _ in range(3):
        world.step(np.r_[direction, -1.0])
    assert np.linalg.norm(world.obs[:3] - start) < 1e-3, "the jam did not hold the arm"
    return world


def _run(world, skill, steps):
    skill.start(world.perceive(), np.array(world.recent).reshape(-1, 4))
    for _ in range(steps):
        if skill.finished(world.obs):
            break
        world.step(skill.action(world.obs))


def test_a_regrasp_frees_an_arm_jammed_in_the_direction_it_was_moving():
    """An arm jammed while reaching down and sideways toward the object (the direction of the
    jam's onset) moves again only once commanded against it: the regrasp's back-off frees it and
    it then hovers over the object; without the back-off its move to the hover point does not
    oppose the jam (closed_loop.RecoverableFaults) and the arm stays where it was."""
    world = _jammed_world(direction=_unit([0.0, 1.0, -1.0]) * 0.5)
    hover = None
    try:
        jammed_at = world.obs[:3].copy()
        _run(world, skills.Regrasp(backoff_steps=0), 30)
        assert world.faults.jam_released_at is None and np.linalg.norm(world.obs[:3] - jammed_at) < 5e-3  # (drift)

        world = _jammed_world(direction=_unit([0.0, 1.0, -1.0]) * 0.5)
        _run(world, skills.Regrasp(), 60)
        hover = np.r_[world.obs[4:6], world.obs[6] + skills.Regrasp.hover]
        assert world.faults.jam_released_at is not None
        assert np.linalg.norm(world.obs[:3] - hover) < 0.02 and world.obs[3] > 0.85
    finally:
        world.close()


def test_a_press_started_beside_the_button_first_goes_above_it():
    """button-press-topdown's press started where the reset leaves the hand (below the button's
    top and 40 cm from it, as after a back-off beside it) rises to the reach's approach point,
    then comes down on the button and presses it; the same press without the approach goes for
    the button diagonally and does not. Started over the button (the nominal chain's hand-over
    from reach, which the monitor may end up to 4 cm off the button) it goes straight down."""
    task = get_task("button-press-topdown")
    world = closed_loop.World(task, action_repeat=2)
    try:
        outcomes = {}
        for name, press in (("approach", skills.make_skill(task.name, "press")),
                            ("straight", dataclasses.replace(skills.make_skill(task.name, "press"), approach=None))):
            world.reset(LAYOUT_SEED, closed_loop.RecoverableFaults(faults.FaultPlan(), 0))
            button = world.obs[4:7].copy()
            assert np.linalg.norm(world.obs[:2] - button[:2]) > 0.1 and world.obs[2] < button[2]
            _run(world, press, 80)
            outcomes[name] = world.success
        assert outcomes == {"approach": True, "straight": False}

        press = skills.make_skill(task.name, "press")
        view = world.obs.copy()
        view[:3] = view[4:7] + (0.03, 0.0, 0.1)
        press.start(view, np.zeros((0, 4)))
        action = press.action(view)
        assert action[2] == -1.0 and action[0] < -0.5          # down at once, closing the 3 cm, no approach
    finally:
        world.close()
