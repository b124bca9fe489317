"""Configs survive the JSON saved next to checkpoints, and every field is documented."""

import ast
import dataclasses
import inspect
import json
import textwrap

import pytest

from models import presets
from models.configs import from_dict, replace, to_dict
from models.dynamics import DynamicsConfig, OvershootingConfig
from models.reward import RewardConfig
from models.sparse_reward import SparseRewardConfig
from models.train_dynamics import DynamicsTrainConfig
from models.train_reward import RewardTrainConfig
from models.train_sparse_reward import SparseRewardTrainConfig
from models.training import RuntimeConfig

CONFIGS = [
    DynamicsConfig,
    OvershootingConfig,
    RewardConfig,
    SparseRewardConfig,
    DynamicsTrainConfig,
    RewardTrainConfig,
    SparseRewardTrainConfig,
    RuntimeConfig,
    presets.Preset,
]


@pytest.mark.parametrize("name", sorted(presets.PRESETS))
def test_json_round_trip(name):
    p = presets.get(name)
    for cfg in (p.dynamics_train, p.reward_train, p.sparse_train):
        back = from_dict(type(cfg), json.loads(json.dumps(to_dict(cfg))))
        assert back == cfg


def test_unknown_field_is_an_error():
    with pytest.raises(ValueError, match="latent_size"):
        from_dict(DynamicsConfig, {"latent_sise": 3})


def test_dotted_replace():
    cfg = replace(presets.get("tiny").dynamics_train, **{"model.latent_size": 32, "seed": 5})
    assert cfg.model.latent_size == 32 and cfg.seed == 5


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_field_has_a_docstring(cls):
    documented = set()
    for klass in cls.__mro__:  # fields inherited from a shared base are documented there
        if not dataclasses.is_dataclass(klass):
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = tree.body[0].body
        for node, nxt in zip(body, body[1:], strict=False):
            if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr):
                if isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
                    documented.add(node.target.id)
    fields = {f.name for f in dataclasses.fields(cls)}
    assert fields <= documented, f"undocumented: {sorted(fields - documented)}"
