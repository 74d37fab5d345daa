"""Tiny randomly initialised transformers models of the real architectures the labelling
backends load (Grounding DINO, OWL-ViT, OWLv2, BLIP, Llama), saved with `save_pretrained` so the
backends load them exactly as they load real weights. For shape and plumbing tests only: the
weights are random, so what they detect or say is meaningless.

    path = save_tiny_owlvit(tmp_path / "owl")        # then OwlDetector(str(path))
"""

from __future__ import annotations

from pathlib import Path

_WORDS = ["a", "an", "the", "red", "blue", "green", "block", "bowl", "ball", "plate", "black", "robotic",
          "gripper", "table", "on", "in", "of", "to", "is", "and", "robot", "task", "describe", "things", "scene"]


def _bert_tokenizer(directory: Path):
    from transformers import BertTokenizerFast

    directory.mkdir(parents=True, exist_ok=True)
    vocab = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", ",", "'", ":"] + _WORDS + list("abcdefghijklmnopqrstuvwxyz")
    (directory / "vocab.txt").write_text("\n".join(dict.fromkeys(vocab)) + "\n")
    return BertTokenizerFast(vocab_file=str(directory / "vocab.txt"))


def _clip_tokenizer(directory: Path):
    from transformers import CLIPTokenizerFast

    directory.mkdir(parents=True, exist_ok=True)
    letters = list("abcdefghijklmnopqrstuvwxyz.,'")
    # Id 0 must not be the start token: OWL-ViT treats queries starting with id 0 as padding.
    vocab = {t: i for i, t in enumerate(["!"] + letters + [c + "</w>" for c in letters]
                                        + ["<|startoftext|>", "<|endoftext|>"])}
    return CLIPTokenizerFast(vocab=vocab, merges=[], pad_token="!")


def save_tiny_grounding_dino(path) -> Path:
    import torch
    from transformers import (BertConfig, GroundingDinoConfig, GroundingDinoForObjectDetection,
                              GroundingDinoImageProcessor, GroundingDinoProcessor, SwinConfig)

    path = Path(path)
    tokenizer = _bert_tokenizer(path / "_tok")
    backbone = SwinConfig(embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=4, image_size=64,
                          out_indices=[3, 4])
    text = BertConfig(vocab_size=tokenizer.vocab_size, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                      intermediate_size=32, max_position_embeddings=64)
    config = GroundingDinoConfig(backbone_config=backbone, text_config=text, d_model=32, encoder_layers=1,
                                 decoder_layers=2, encoder_attention_heads=2, decoder_attention_heads=2,
                                 encoder_ffn_dim=32, decoder_ffn_dim=32, num_queries=10, num_feature_levels=2,
                                 encoder_n_points=1, decoder_n_points=1, max_text_len=32, use_timm_backbone=False,
                                 use_pretrained_backbone=False)
    torch.manual_seed(0)
    GroundingDinoForObjectDetection(config).save_pretrained(path)
    processor = GroundingDinoProcessor(GroundingDinoImageProcessor(size={"shortest_edge": 64, "longest_edge": 64}),
                                       tokenizer)
    processor.save_pretrained(path)
    return path


def save_tiny_owl(path, version: str = "owlvit") -> Path:
    import torch
    import transformers as t

    path = Path(path)
    tokenizer = _clip_tokenizer(path / "_tok")
    prefix = "OwlViT" if version == "owlvit" else "Owlv2"
    text = dict(vocab_size=len(tokenizer), bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                pad_token_id=0, hidden_size=32, intermediate_size=37, num_hidden_layers=1,
                num_attention_heads=2, max_position_embeddings=64)
    vision = dict(hidden_size=32, intermediate_size=37, num_hidden_layers=1, num_attention_heads=2,
                  image_size=32, patch_size=8)
    config = getattr(t, f"{prefix}Config")(text_config=text, vision_config=vision, projection_dim=32)
    torch.manual_seed(0)
    getattr(t, f"{prefix}ForObjectDetection")(config).save_pretrained(path)
    image_processor = getattr(t, f"{prefix}ImageProcessor")(size={"height": 32, "width": 32},
                                                            crop_size={"height": 32, "width": 32})
    getattr(t, f"{prefix}Processor")(image_processor, tokenizer).save_pretrained(path)
    return path


def save_tiny_blip(path) -> Path:
    import torch
    from transformers import (BlipConfig, BlipForConditionalGeneration, BlipImageProcessor, BlipProcessor)

    path = Path(path)
    tokenizer = _bert_tokenizer(path / "_tok")
    config = BlipConfig(
        text_config=dict(vocab_size=tokenizer.vocab_size, hidden_size=32, intermediate_size=37, num_hidden_layers=1,
                         num_attention_heads=2, max_position_embeddings=512, bos_token_id=2, sep_token_id=3,
                         pad_token_id=0),
        vision_config=dict(hidden_size=32, intermediate_size=37, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=8),
        projection_dim=16)
    torch.manual_seed(0)
    BlipForConditionalGeneration(config).save_pretrained(path)
    BlipProcessor(BlipImageProcessor(size={"height": 32, "width": 32}), tokenizer).save_pretrained(path)
    return path


def save_tiny_llama(path, tokenizer_dir) -> Path:
    import torch
    from transformers import AutoTokenizer, LlamaConfig, LlamaForCausalLM

    path = Path(path)
    tokenizer = AutoTokenizer.from_pretrained(str(tokenizer_dir))
    config = LlamaConfig(vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=4096)
    torch.manual_seed(0)
    LlamaForCausalLM(config).save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path


def save_tiny_sam(path) -> Path:
    import torch
    from transformers import SamConfig, SamImageProcessor, SamModel, SamProcessor

    path = Path(path)
    config = SamConfig(
        vision_config=dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, image_size=64, patch_size=16,
                           output_channels=16, window_size=2, global_attn_indexes=[0], mlp_dim=32, num_pos_feats=8),
        prompt_encoder_config=dict(hidden_size=16, image_size=64, patch_size=16, mask_input_channels=4),
        mask_decoder_config=dict(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, mlp_dim=32,
                                 iou_head_hidden_dim=16))
    torch.manual_seed(0)
    SamModel(config).save_pretrained(path)
    SamProcessor(SamImageProcessor(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64})).save_pretrained(path)
    return path
