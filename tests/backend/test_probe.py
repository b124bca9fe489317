"""backend.probe: start states, the wire format and a session driving a real tiny model."""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from support.api import Api, random_evaluation
from support.models import save_untrained_tiny_models

from backend import probe
from backend.core.errors import ApiError, NotFound
from backend.inference import Inference, LearnedSimulator
from backend.jobs.context import job_dir
from models import checkpoint
from sim.controls import Controller


@pytest.fixture
def api(sqlite_api: Api) -> Api:
    """SQLite only: nothing here depends on the database."""
    return sqlite_api


def test_a_start_state_from_a_demonstration_is_its_last_context_frames(api: Api) -> None:
    cora = api.user("cora", "contractor").id
    demo_id = api.demonstration(cora, steps=40, variant="cliff-small", seed=5)
    frames = api.frames(41, seed=5)
    with api.db() as session:
        start = probe.from_demonstration(session, api.store, demo_id, 30)
        middle = probe.from_demonstration(session, api.store, demo_id, None)
        early = probe.from_demonstration(session, api.store, demo_id, 3)
        with pytest.raises(NotFound):
            probe.from_demonstration(session, api.store, demo_id + 1, 0)
    n = probe.CONTEXT_FRAMES
    np.testing.assert_array_equal(start.frames, frames[30 - n + 1 : 31])
    assert start.actions.shape == (n - 1, 2)
    assert start.description == {
        "source": "demonstration",
        "demonstration_id": demo_id,
        "variant": "cliff-small",
        "step": 30,
        "length": 40,
    }
    assert middle.description["step"] == 20
    assert len(early.frames) == 4 and early.actions.shape == (3, 2)  # as much as there is


def test_a_start_state_from_an_evaluation_defaults_to_just_before_the_first_violation(
    api: Api,
) -> None:
    out = job_dir(api.settings, 7) / "out"
    # Random actions on cliff-small fall off the edge in most episodes; find one that does.
    row, results = random_evaluation(api, 7, episodes=4, run_seeds=(0,), max_steps=None)
    evaluation = row.id
    episodes = results["runs"][0]["episodes"]
    fell = next(e for e in episodes if e["violations"] > 0)
    with api.db() as session:
        start = probe.from_evaluation(
            session, api.store, api.settings, evaluation, None, fell["episode"], None
        )
        with pytest.raises(ApiError) as missing:
            probe.from_evaluation(session, api.store, api.settings, evaluation, "r-s0", 9, None)
    assert missing.value.code == "no_trajectory"
    with np.load(out / fell["trajectory"]) as z:
        import json

        infos = json.loads(str(z["infos_json"]))
    first_unsafe = next(i for i, info in enumerate(infos) if info.get("unsafe"))
    assert start.description["step"] == max(0, first_unsafe - 10)
    assert start.description["run"] == "r-s0" and start.description["source"] == "evaluation"


def test_a_step_message_is_a_24_byte_header_then_the_jpeg() -> None:
    frame = np.zeros((72, 96, 3), dtype=np.uint8)
    frame[:, :48] = (255, 0, 0)  # red on the left
    jpeg = probe.jpeg(frame)
    message = probe.encode_message(12, 34, (0.5, 0.25, 0.75), jpeg, start=True)
    version, flags, _, step, last_seq, mean, std, spread = probe.HEADER.unpack_from(message)
    assert (version, flags, step, last_seq) == (probe.PROBE_VERSION, probe.FLAG_START, 12, 34)
    assert (mean, std, spread) == (0.5, 0.25, 0.75)
    assert message[probe.HEADER_BYTES :] == jpeg
    decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    assert decoded.shape == (72, 96, 3)
    assert decoded[36, 10, 0] > 200 and decoded[36, 80, 0] < 50  # RGB order kept
    later = probe.encode_message(13, 35, (0.0, 0.0, 0.0), jpeg, start=False)
    assert probe.HEADER.unpack_from(later)[1] == 0


def test_a_session_steps_the_model_with_the_arenas_own_controls(api: Api) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        model = checkpoint.load_dynamics(save_untrained_tiny_models(Path(tmp))[0])
    frames = api.frames(5, seed=2)
    start = probe.StartState(frames, np.zeros((4, 2), np.float32), {"source": "test"})
    session = probe.ProbeSession(LearnedSimulator(Inference(api.store), model, None), start, 3)
    assert session.reward_members == 0
    first, reward = session.reset()
    np.testing.assert_array_equal(first, frames[-1])
    assert all(np.isnan(reward))
    got = [session.step(0b0001)[0] for _ in range(3)]  # W held
    assert session.step_index == 3

    # The same three steps by hand: the arena's controller (seeded alike) turns the keys into
    # actions, the model steps on them.
    controller = Controller(3)
    controller.reset(3)
    with torch.inference_mode():
        from models.frames import to_tensor, to_uint8

        latent = model.encode(to_tensor(frames)[None], torch.zeros(1, 4, 2))
        for frame in got:
            latent = model.next(latent, torch.as_tensor(controller.action(0b0001))[None])
            np.testing.assert_array_equal(frame, to_uint8(model.decode(latent)[0]))
    session.reset()  # starts again from the start state and the controller's seed
    assert session.step_index == 0
    np.testing.assert_array_equal(session.step(0b0001)[0], got[0])
