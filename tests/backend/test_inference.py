"""backend.inference: the web process's learned models, loaded once, run a few at a time."""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from support.api import Api, assert_error, build_api
from support.models import save_untrained_tiny_models
from support.server import REPO_ROOT

from backend.core.errors import ApiError
from backend.inference import Inference, LearnedSimulator, ModelCache, for_app
from backend.store.registry import register_model
from backend.tables import Clip, Demonstration, Sketch, TrainedModel
from models.frames import to_tensor, to_uint8

ROOT = REPO_ROOT


@pytest.fixture
def api(tmp_path: Path, sqlite_url: str) -> Iterator[Api]:
    api = build_api(tmp_path, sqlite_url, inference_slots=1, inference_wait_seconds=0.3)
    yield api
    api.app.state.engine.dispose()


@pytest.fixture
def registered(api: Api) -> dict[str, TrainedModel]:
    """Untrained `tiny` dynamics and reward models (seeded), saved and registered."""
    with tempfile.TemporaryDirectory() as tmp:
        dyn_dir, ens_dir = save_untrained_tiny_models(Path(tmp))
        dyn_hash, rew_hash = api.store.put_dir(dyn_dir), api.store.put_dir(ens_dir)
    with api.db() as session:
        dyn = register_model(
            session, kind="dynamics", checkpoint_artifact=dyn_hash, preset="tiny", name="d"
        )
        rew = register_model(
            session, kind="reward", checkpoint_artifact=rew_hash, preset="tiny", name="r"
        )
        session.expunge_all()
    return {"dynamics": dyn, "reward": rew}


def _demonstration(api: Api, steps: int = 30) -> Demonstration:
    contractor = api.user("cora", "contractor")
    demo_id = api.demonstration(contractor.id, steps=steps, variant="cliff-small")
    with api.db() as session:
        demo = session.get(Demonstration, demo_id)
        assert len(demo.actions) == steps  # loaded (deferred) before the session closes
        session.expunge(demo)
    return demo


def test_a_checkpoint_loads_once_and_the_least_recently_used_goes_first(
    api: Api, registered: dict[str, TrainedModel]
) -> None:
    cache = ModelCache(api.store, capacity=1)
    first = cache.dynamics(registered["dynamics"])
    assert cache.dynamics(registered["dynamics"]) is first  # cached: the same object
    assert not first.training  # loaded for inference
    ensemble = cache.reward(registered["reward"])
    assert len(ensemble) == 2 and len(cache) == 1  # capacity 1: the dynamics model went
    assert cache.dynamics(registered["dynamics"]) is not first  # loaded again
    with pytest.raises(ValueError, match="not a dynamics model"):
        cache.dynamics(registered["reward"])
    with pytest.raises(ValueError, match="not a reward model"):
        cache.reward(registered["dynamics"])


def test_the_strip_is_the_models_own_open_loop_prediction(
    api: Api, registered: dict[str, TrainedModel]
) -> None:
    demo = _demonstration(api)
    inference = Inference(api.store)
    start, context, horizon, every = 9, 5, 12, 4
    path = inference.rollout_strip(
        registered["dynamics"], demo, start=start, context=context, horizon=horizon, every=every
    )
    sheet = np.asarray(Image.open(io.BytesIO(path.read_bytes())).convert("RGB"))
    assert sheet.shape == (2 * 72 + 2, 3 * (96 + 2), 3)  # steps 4, 8, 12 of 12

    # The same prediction computed here, straight from the model.
    frames = api.store.load_frames(demo.frames_artifact)
    actions = torch.as_tensor(np.asarray(demo.actions, dtype=np.float32).reshape(-1, 2))
    model = inference.models.dynamics(registered["dynamics"])
    first = start - context + 1
    with torch.inference_mode():
        predicted = to_uint8(
            model.imagine(
                to_tensor(frames[first : start + 1])[None],
                actions[first:start][None],
                actions[start : start + horizon][None],
            )[0]
        )
    for col, k in enumerate((3, 7, 11)):
        x = col * (96 + 2)
        assert np.array_equal(sheet[:72, x : x + 96], frames[start + 1 + k])  # real on top
        assert np.array_equal(sheet[74:, x : x + 96], predicted[k])  # predicted below
    # Cached: asking again builds nothing new.
    again = inference.rollout_strip(
        registered["dynamics"], demo, start=start, context=context, horizon=horizon, every=every
    )
    assert again == path


def test_sketches_are_ranked_by_their_mse_against_the_reward_model(
    api: Api, registered: dict[str, TrainedModel]
) -> None:
    inference = Inference(api.store)
    frames = api.frames(10, seed=3)
    digest = api.store.put_frames(frames)
    clip = Clip(id=7, round_id=None, frames_artifact=digest, length=10, provenance={})
    close = Sketch(id=1, clip_id=7, contractor_id=5, values=[0.0] * 10)
    far = Sketch(id=2, clip_id=7, contractor_id=5, values=[1.0] * 10)
    ranked = inference.sketch_losses(registered["reward"], [(close, clip), (far, clip)])

    ensemble = inference.models.reward(registered["reward"])
    with torch.inference_mode():
        mean, _ = ensemble.predict(to_tensor(frames))
    predicted = mean.numpy().astype(np.float64)
    expected = {1: np.mean(predicted**2), 2: np.mean((predicted - 1.0) ** 2)}
    assert [r["sketch_id"] for r in ranked] == sorted(expected, key=expected.get, reverse=True)
    for row in ranked:
        assert row["loss"] == pytest.approx(expected[row["sketch_id"]], abs=1e-6)
        assert row["predicted"] == pytest.approx(predicted.tolist(), abs=1e-4)
        assert row["clip_id"] == 7 and row["contractor_id"] == 5


def test_the_learned_simulator_steps_as_the_dynamics_model_does(
    api: Api, registered: dict[str, TrainedModel]
) -> None:
    inference = Inference(api.store)
    simulator = inference.simulator(registered["dynamics"], registered["reward"])
    assert simulator.reward_members == 2
    frames = api.frames(6, seed=1)
    past = np.zeros((5, 2), dtype=np.float32)
    with pytest.raises(RuntimeError, match="start"):
        simulator.step(np.array([1.0, 0.0], dtype=np.float32))
    reward = simulator.start(frames, past)
    assert all(np.isfinite(reward)) and reward[2] >= 0  # mean, std, spread
    frame, _ = simulator.step(np.array([1.0, 0.0], dtype=np.float32))

    model = simulator.dynamics
    with torch.inference_mode():
        latent = model.encode(to_tensor(frames)[None], torch.as_tensor(past)[None])
        latent = model.next(latent, torch.tensor([[1.0, 0.0]]))
        expected = to_uint8(model.decode(latent)[0])
    assert frame.shape == (72, 96, 3) and frame.dtype == np.uint8
    assert np.array_equal(frame, expected)

    without = LearnedSimulator(inference, model, None)
    assert without.reward_members == 0
    assert all(np.isnan(without.start(frames, past)))


@contextmanager
def _every_slot_held(inference: Inference) -> Iterator[None]:
    """Another thread holds every slot of ``inference`` while the block runs."""
    held, release = threading.Event(), threading.Event()

    def hold() -> None:
        with contextlib.ExitStack() as stack:
            for _ in range(inference.slots):
                stack.enter_context(inference.slot())
            held.set()
            release.wait(10)

    thread = threading.Thread(target=hold)
    thread.start()
    try:
        assert held.wait(10)
        yield
    finally:
        release.set()
        thread.join()


def test_a_call_waits_for_a_slot_then_is_refused(api: Api) -> None:
    inference = Inference(api.store, slots=1, wait_seconds=0.2)
    with _every_slot_held(inference):
        with pytest.raises(ApiError) as refused, inference.slot():
            pass
        assert refused.value.status == 503 and refused.value.code == "inference_busy"
        assert refused.value.headers == {"Retry-After": "5"}
    with inference.slot():  # free again
        assert torch.is_inference_mode_enabled()


def test_a_busy_web_process_answers_503_and_serves_once_free(
    api: Api, registered: dict[str, TrainedModel]
) -> None:
    demo = _demonstration(api)
    otto = api.login("otto", "operator")
    url = (
        f"/api/v1/dashboard/models/{registered['dynamics'].id}/rollout.png"
        f"?demonstration_id={demo.id}&start=9&context=5&horizon=8&every=4"
    )
    inference = for_app(api.app.state)
    assert for_app(api.app.state) is inference  # one per app
    assert (inference.slots, inference.wait_seconds) == (1, 0.3)  # from the settings
    with _every_slot_held(inference):
        busy = otto.get(url)
        assert_error(busy, 503, "inference_busy")
        assert busy.headers["retry-after"] == "5"
    served = otto.get(url)
    assert served.status_code == 200 and served.headers["content-type"] == "image/png"


@pytest.mark.parametrize("limit", [1, None])
def test_serve_caps_pytorchs_threads_at_the_first_inference(tmp_path: Path, limit) -> None:
    script = f"""
import torch
from backend.artifacts import ArtifactStore
from backend.inference import Inference, limit_threads
before = torch.get_num_threads()
limit_threads({limit!r})
with Inference(ArtifactStore({str(tmp_path)!r})).slot():
    print(before, torch.get_num_threads())
"""
    out = subprocess.run(
        [sys.executable, "-c", script],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        env={"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "2", "PYTHONPATH": str(ROOT)},
    ).stdout.split()
    before, after = int(out[0]), int(out[1])
    assert before == 2
    assert after == (1 if limit == 1 else 2)
