"""The JSON form of the run configs (cvptools.training.config.config_to_dict / config_from_dict),
shared by TrainConfig and AdaptConfig: exact round trips and the messages of bad input."""

from __future__ import annotations

import json

import pytest

from cvptools.training.adapt import AdaptConfig
from cvptools.training.config import TrainConfig, config_from_dict, config_to_dict


def test_round_trip_through_json_keeps_every_field():
    t = TrainConfig(milestones=(3, 5), thresholds=(0.5, 2.0), dtu_train_scans=(1, 4))
    d = config_to_dict(t)
    assert d["milestones"] == [3, 5] and d["thresholds"] == [0.5, 2.0]  # tuples -> lists
    assert TrainConfig.from_dict(json.loads(json.dumps(d))) == t
    a = AdaptConfig(scenes=("x", "y"), steps=7, smoothness=0.5)
    assert a.to_dict()["scenes"] == ["x", "y"]
    assert AdaptConfig.from_dict(json.loads(json.dumps(a.to_dict()))) == a


def test_missing_fields_keep_defaults():
    assert config_from_dict(TrainConfig, {"epochs": 3}, "f.json", "training config") == \
        TrainConfig(epochs=3)


@pytest.mark.parametrize("cls,article,what", [
    (TrainConfig, "a", "training config"),
    (AdaptConfig, "an", "adaptation config"),
])
def test_bad_input_is_named(cls, article, what):
    with pytest.raises(ValueError, match=rf"^run\.json: {article} {what} must be a JSON "
                                         r"object$"):
        cls.from_dict([1, 2], where="run.json")
    extra = {"scenes": ["s"]} if cls is AdaptConfig else {}
    with pytest.raises(ValueError, match=rf"^resume: unknown {what} keys \['nope', 'zz'\]$"):
        cls.from_dict({**extra, "zz": 1, "nope": 2}, where="resume")
