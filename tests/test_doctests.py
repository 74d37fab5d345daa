"""The `>>>` examples of the package's docstrings run and pass (they are documentation a user copies).

MODULES lists the modules whose examples are kept runnable and fast (examples that need a trained
checkpoint or a dataset are written as prose instead). Same checks as
`python -m pytest --doctest-modules <module>`; each module is one test, so a failure names it.
"""

import doctest
import importlib
import io

import pytest

MODULES = [
    "ecot_jax.data.normalization",
    "ecot_jax.data.oxe.conversions",
    "ecot_jax.data.oxe.specs",
    "ecot_jax.data.reasoning_schema",
    "ecot_jax.data.registry",
    "ecot_jax.data.statistics",
    "ecot_jax.data.transforms",
    "ecot_jax.eval.metrics",
    "ecot_jax.eval.visualize",
    "ecot_jax.inference.generation",
    "ecot_jax.sim.adapters",
    "ecot_jax.sim.adapters.conversions",
    "ecot_jax.sim.adapters.libero",
    "ecot_jax.sim.adapters.simpler",
    "ecot_jax.text.actions",
    "ecot_jax.text.batches",
    "ecot_jax.text.chains",
    "ecot_jax.text.kinds",
    "ecot_jax.text.prompts",
    "ecot_jax.text.tokenizer",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_pass(name):
    module = importlib.import_module(name)
    tests = doctest.DocTestFinder(exclude_empty=True).find(module, module.__name__)
    assert sum(len(test.examples) for test in tests), f"{name} has no >>> examples: drop it from MODULES"
    report = io.StringIO()
    runner = doctest.DocTestRunner(verbose=False)
    for test in tests:
        runner.run(test, out=report.write)
    assert runner.summarize(verbose=False).failed == 0, report.getvalue()
