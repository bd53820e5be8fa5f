"""Errors that quote a library's message stay one line: YAML marks, torch's refusal of unsafe
weights, a state dict that does not fit."""

from __future__ import annotations

import os
import warnings

import pytest
import torch
import yaml
from helpers import tiny_overrides

from transcamp import cli
from transcamp.config import load_config, parse_override
from transcamp.errors import TransCampError, one_line
from transcamp.model.backbones import build_backbone


class _Payload:
    def __reduce__(self):
        return (os.system, ("echo planted",))


def test_yaml_errors_are_one_line_with_the_line_and_column(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text('train:\n  steps: 3\nmodel:\n  variant: !!python/object/apply:os.system ["echo hi"]\n')
    with pytest.raises(TransCampError) as info:
        load_config(str(bad), [])
    text = str(info.value)
    assert "\n" not in text and str(bad) in text and "line 4, column 12" in text
    with pytest.raises(TransCampError) as info:
        parse_override("train.steps=[1, 2")
    assert "\n" not in str(info.value) and "--set" in str(info.value)


def test_one_line_joins_and_bounds_other_messages():
    assert one_line(RuntimeError("a\n\n  b\n")) == "a b"
    assert len(one_line(RuntimeError("x" * 1000))) == 300
    with pytest.raises(yaml.YAMLError) as info:
        yaml.safe_load("a: [1")
    assert one_line(info.value).startswith("line ")


def test_hostile_and_mismatched_backbone_weights_are_one_line(tmp_path):
    hostile = tmp_path / "hostile.pt"
    torch.save({"state_dict": _Payload()}, hostile)
    with pytest.raises(TransCampError) as info:
        build_backbone("resnet18", str(hostile))
    text = str(info.value)
    assert "\n" not in text and "backbone.weights" in text and "could run code" in text
    other = tmp_path / "other.pt"
    torch.save({"fc.weight": torch.zeros(2, 2)}, other)
    with pytest.raises(TransCampError) as info:
        build_backbone("resnet18", str(other))
    assert "\n" not in str(info.value) and "do not fit" in str(info.value)


def test_train_with_hostile_backbone_weights_is_one_error_and_no_fallback(synth_scene, tmp_path, capsys):
    """A bad weights file is the user's error: the ONNX runtime path does not warn and fall back to
    PyTorch first (which then failed again), it stops with one line."""
    hostile = tmp_path / "hostile.pt"
    torch.save({"state_dict": _Payload()}, hostile)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = cli.main(["train", "--config", "synth", "--out", str(tmp_path / "run"),
                         *[a for o in tiny_overrides(synth_scene, tmp_path / "cache", f"backbone.weights={hostile}")
                           for a in ("--set", o)]])
    assert code == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "backbone.weights" in err[0] and "could run code" in err[0], err
    assert not [w for w in caught if "running it in PyTorch" in str(w.message)]
