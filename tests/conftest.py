"""Test-session set-up: 8 simulated CPU devices for the sharding tests, quiet TensorFlow.

Set before JAX or TensorFlow is imported anywhere, so every test sees the same platform.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")  # as the quiet command lines run TensorFlow (ecot_jax.quiet)
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


import pytest  # noqa: E402  (after the environment above)


@pytest.fixture(scope="session")
def tiny_tokenizer_dir(tmp_path_factory):
    from ecot_jax.testing.tiny_tokenizer import build_tiny_tokenizer

    return build_tiny_tokenizer(tmp_path_factory.mktemp("tiny_tokenizer"))


@pytest.fixture(scope="session")
def tiny_tokenizer(tiny_tokenizer_dir):
    from ecot_jax.text.tokenizer import load_tokenizer

    return load_tokenizer(tiny_tokenizer_dir)


@pytest.fixture(scope="session")
def world_words_tokenizer(tmp_path_factory):
    """A tokenizer with the world's colour and kind words as single tokens, as the synthetic world's
    own (the word align stage aims each patch at one token per word)."""
    from ecot_jax.text.tokenizer import train_tiny_tokenizer
    from ecot_jax.training.tower_targets import COLOUR_CLASSES, KIND_CLASSES

    texts = [f"the {colour} {kind} on the table near the gripper; open gripper, close gripper"
             for colour in COLOUR_CLASSES[2:] for kind in KIND_CLASSES[2:]] * 10
    return train_tiny_tokenizer(texts, tmp_path_factory.mktemp("world_words") / "tokenizer")


@pytest.fixture(scope="session")
def random_checkpoint_dir(tmp_path_factory, tiny_tokenizer_dir):
    """A random-weight checkpoint of the small test model (lm_head sharpened so greedy decoding is
    far from float ties; its chains and actions are garbage), built once per session."""
    from ecot_jax.testing.random_checkpoint import example_norm_stats, save_random_checkpoint, small_vla_config

    return save_random_checkpoint(tmp_path_factory.mktemp("random_checkpoint") / "random", small_vla_config(),
                                  tiny_tokenizer_dir, example_norm_stats(), logit_scale=30.0)


@pytest.fixture(scope="session")
def demo_base_policy():
    """`ECoTPolicy` on the memorised demo checkpoint, loaded once per session so every test module
    reuses its compiled sampler programs (use `.with_options()` for fresh episode state)."""
    from ecot_jax.inference.policy import ECoTPolicy
    from ecot_jax.testing.random_checkpoint import demo_checkpoint

    directory, _ = demo_checkpoint()
    return ECoTPolicy.from_checkpoint(directory, unnorm_key="bridge_orig", max_new_tokens=160)


@pytest.fixture(scope="session")
def small_synthetic_world(tmp_path_factory):
    """A small generated world (4 Bridge, 2 fractal, 2 taco episodes, 8 VLM rows) shared by the loader
    and data-state tests; read-only for them (its statistics cache fills on first use)."""
    from ecot_jax.synthetic import WorldSize, ensure_synthetic

    root = tmp_path_factory.mktemp("world") / "synthetic"
    return str(ensure_synthetic(root, size=WorldSize(4, 2, 2, 8), progress=False))


@pytest.fixture
def load_tool(monkeypatch):
    """Imports a script of `tools/` (not a package) by name, e.g. `load_tool("ship_base")`; it is
    registered in `sys.modules` for the test (dataclasses look their module up there)."""
    import importlib.util
    import sys
    from pathlib import Path

    def load(name: str):
        path = Path(__file__).resolve().parents[1] / "tools" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        monkeypatch.setitem(sys.modules, name, module)
        spec.loader.exec_module(module)
        return module

    return load
