"""Parameter counts at paper scale against the appendix."""

import json

import pytest
from typer.testing import CliRunner

from models import presets
from models.cli import app

# Appendix numbers: "The encoder residual network consists of 100k parameters, and the encoder
# LSTM consists of 18M parameters", next-state LSTM "4M", decoder "28M".
APPENDIX = {
    "encoder_resnet": 100e3,
    "encoder_lstm": 18e6,
    "next_state_lstm": 4e6,
    "decoder": 28e6,
}


@pytest.mark.parametrize("key", sorted(APPENDIX))
def test_paper_dynamics_counts_within_10_percent(key):
    counts = presets.parameter_counts("paper")
    assert abs(counts[key] - APPENDIX[key]) <= 0.1 * APPENDIX[key], counts


def test_paper_reward_model_count_is_the_pseudocode():
    # The appendix's prose says 2.2M, but its pseudocode (three stages [16, 32, 32], flatten
    # 32 x 9 x 12 = 3456, linear 128, linear 128, linear 1) has 556,737 parameters; nothing in
    # the pseudocode reaches 2.2M without changing its stated widths. We follow the pseudocode
    # and pin its exact count so a change of architecture shows up here.
    convs = 97_600  # the same residual network as the dynamics encoder
    head = 3456 * 128 + 128 + 128 * 128 + 128 + 128 + 1
    assert presets.parameter_counts("paper")["reward_model"] == convs + head == 556_737


def test_presets_change_sizes_and_small_adds_only_the_frame_skip_path():
    import dataclasses

    from models.dynamics import DynamicsModel

    def structure(config) -> list[str]:  # noqa: ANN001
        return [type(m).__name__ for m in DynamicsModel(config).modules()]

    kinds = {name: structure(presets.get(name).dynamics) for name in presets.PRESETS}
    assert kinds["tiny"] == kinds["paper"]
    # `small`'s one change of structure (models/presets.py): the warp, and nothing else.
    small = presets.get("small").dynamics
    assert small.frame_skip == "warp"
    assert structure(dataclasses.replace(small, frame_skip="none")) == kinds["paper"]
    extra = list(kinds["small"])
    for name in kinds["paper"]:
        extra.remove(name)
    assert sorted(extra) == ["FrameWarp", "Linear"]


def test_params_cli_prints_json():
    result = CliRunner().invoke(app, ["params", "--preset", "tiny"])
    assert result.exit_code == 0, result.output
    counts = json.loads(result.output)
    assert set(counts) == {
        "encoder_resnet",
        "encoder_lstm",
        "next_state_lstm",
        "decoder",
        "reward_model",
    }
    assert counts == presets.parameter_counts("tiny")


def test_unknown_preset_lists_the_known_ones():
    with pytest.raises(ValueError, match="tiny"):
        presets.get("huge")
