"""The family registry (issue 35): checkpoints, packs and models are recognised by it alone, anything else is
refused in one line listing the families it knows, and each family declares what the shared code asks of it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from runtime.errors import BadInputError, CheckpointError
from runtime.family import (REGISTRY, Family, family_named, family_of_config, family_of_config_name, family_of_embedded,
                            family_of_model, names)
from runtime.pack_schema import COMMON_COLUMNS

ROOT = Path(__file__).resolve().parents[2]


def test_an_unknown_model_is_refused_not_taken_for_pi05():
    """Bundle.family answered "pi05" for anything that was not an X-VLA."""
    with pytest.raises(BadInputError, match=r"a Linear is no model of a family rMuscle runs, not 'pi05' or 'xvla' or 'groot'"):
        family_of_model(torch.nn.Linear(2, 2))


def test_unknown_names_types_and_configs_are_refused_listing_the_families():
    with pytest.raises(BadInputError, match=r"model family 'act' is not one rMuscle runs, not 'pi05' or 'xvla' or "
                                            r"'groot' \(π0.5, X-VLA, GR00T N1.6\)"):
        family_named("act")
    with pytest.raises(CheckpointError, match=r"config.json describes a 'act' policy, not 'pi05' or 'xvla'"):
        family_of_config({"type": "act"}, "ckpt/config.json")
    # Isaac-GR00T's config.json names its model by `model_type`, not LeRobot's `type`
    assert family_of_config({"model_type": "Gr00tN1d6"}, "ckpt/config.json").name == "groot"
    with pytest.raises(CheckpointError, match=r"describes a 'Gr00tN1d5' policy"):
        family_of_config({"model_type": "Gr00tN1d5"}, "ckpt/config.json")
    with pytest.raises(BadInputError, match=r"--config 'huge' names no model config \(π0.5: .*bench.*; X-VLA: .*xvla_bench"):
        family_of_config_name("huge")
    assert family_of_config_name("xvla_bench").name == "xvla" and family_of_config_name("bench").name == "pi05"
    assert family_of_config_name("groot_bench").name == "groot"
    assert family_of_embedded("embedded-xvla").name == "xvla" and family_of_embedded("elsewhere") is None


@pytest.mark.parametrize("name", list(REGISTRY))
def test_each_family_declares_what_the_shared_code_asks(name):
    fam = family_named(name)
    assert isinstance(fam, Family) and fam.name == name and fam.label
    for attr in ("embedded", "embedded_dir", "tokenizer", "tiny_config", "bench_config", "embedded_config",
                 "embedded_recipe", "nirvana_prefix", "takes_config", "pack_schema", "pack_sizes", "pack_attrs"):
        assert getattr(type(fam), attr, None) is not None, f"{name} does not declare {attr}"
    assert set(COMMON_COLUMNS) <= set(fam.pack_schema) and fam.tokenizer.is_file()
    assert (fam.embedded_dir / "model.safetensors").is_file()
    assert {fam.tiny_config, fam.bench_config, fam.embedded_config} <= set(fam.config_names()) | {"tiny"}
    for method in ("check_files", "owns", "load_bundle", "config", "config_from_dict", "config_names", "runner",
                   "image_size", "shipped_tokenizer", "check_pack_sizes", "pack_compact", "read_entry",
                   "rebuild_entry", "entry_nbytes", "training_loss", "new_model", "new_checkpoint", "export",
                   "random_bundle"):
        assert getattr(type(fam), method) is not getattr(Family, method, None), f"{name} leaves {method} to the base"
    model = fam.new_model(fam.tiny_config, seed=0)
    assert fam.owns(model) and family_of_model(model) is fam
    assert fam.config_from_dict(json.loads(json.dumps(model.cfg.to_dict()))) == model.cfg


def test_the_registry_and_the_declarations_import_no_torch():
    """The command line recognises a checkpoint and refuses a bad one before any tensor library loads."""
    code = ("import sys; from runtime.family import family_named, names; [family_named(n).pack_schema for n in names()]; "
            "import runtime.pack, runtime.sources; print(sorted(m for m in ('torch', 'transformers', 'lerobot') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]" and names() == ("pi05", "xvla", "groot")
