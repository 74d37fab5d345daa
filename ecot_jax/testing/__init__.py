"""Fixtures shared by the tests and the benches: random and demo checkpoints, fake training
batches, tiny Hugging Face OpenVLA checkpoints with their PyTorch references, TFDS fixture builds
and a tiny trained tokenizer. Nothing in the product imports this package; the PyTorch parts need
the `test` extra (`pip install -e '.[test]'`).
"""
