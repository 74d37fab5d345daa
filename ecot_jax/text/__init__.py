"""The text layer: everything between strings and token ids, no model, data or training imports.

- `tokenizer`: load Hugging Face tokenizers; train tiny Llama-style ones (tests, synthetic data).
- `prompts`: Prismatic's "pure" and "vicuna" prompt templates; the robot question.
- `actions`: OpenVLA's action binning onto the last 256 ids of the vocabulary (numpy and jax).
- `chains`: ECoT reasoning chains: tags, layouts, build from the ECoT JSON, dropout, parse.
- `kinds`: `TokenKind`, what each token of a batch is (prompt, tag span, action, EOS, ...).
- `batches`: `TokenBatcher` -> `TokenBatch` (ids, token/loss masks, kinds) for training and prompts.
"""
