#!/usr/bin/env python3
"""Builds the T5 parity fixture in model/tests/fixtures/t5_tiny/.

A tiny randomly initialised T5 v1.1-style encoder (gated-gelu) from Hugging Face
`transformers`, a tiny Unigram tokenizer trained with the `tokenizers` package
(Metaspace, T5 special tokens <pad>=0 </s>=1 <unk>=2, template "$A </s>"), and the
reference outputs that `model/tests/t5_parity.rs` compares against (max abs error
<= 1e-4 in f32). The Rust test needs only the committed files, not Python.

Regenerate (from the repository root; the outputs are deterministic for a given
torch/transformers version):

    python3 -m venv /tmp/t5venv
    /tmp/t5venv/bin/pip install torch transformers safetensors tokenizers numpy
    /tmp/t5venv/bin/python model/scripts/make_t5_fixture.py

Written files:
  config.json            transformers T5Config (save_pretrained)
  model.safetensors      T5EncoderModel weights (save_pretrained, f32)
  tokenizer.json         tokenizers Unigram tokenizer
  expected.safetensors   reference tensors:
      single_{i}_ids [1, L_i] int64, single_{i}_out [1, L_i, d_model] f32
          each sentence alone, no padding, attention mask all ones
      batch_ids [B, Lmax] int64, batch_mask [B, Lmax] int64, batch_out [B, Lmax, d_model]
          all sentences padded together with <pad> and attention_mask
      bucket_rel [599] int64, buckets [599] int64
          transformers' bidirectional relative position bucket of each relative
          position key - query in -299..299 (32 buckets, max distance 128): covers the
          log-spaced range and the clamp, for sequences up to 300 tokens
  expected.json          the sentences and their token ids (human-readable record)
"""

import json
import os
import pathlib

import torch
from safetensors.torch import save_file
from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
from transformers import T5Config, T5EncoderModel

SEED = 20261214
OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "t5_tiny"

CORPUS = [
    "fly forward along the street until you reach the red building",
    "turn left at the second intersection and climb to the rooftop",
    "go up, then fly straight past the tall tower on your right",
    "descend slowly and land next to the blue car",
    "turn right and follow the road towards the park",
    "move backward a little and rotate to face the river",
    "ascend above the trees and head north to the bridge",
    "stop in front of the white house with the green door",
    "fly left around the fountain, then continue forward",
    "go down to the street level near the bus stop",
]

# Sentences for the reference outputs: different lengths (one longer than the
# exact-bucket range of 8 so log-spaced buckets are used), one with words unseen in
# the corpus (exercises <unk>-free subword fallback of Unigram on known characters).
SENTENCES = [
    "fly forward",
    "turn left at the second intersection and climb to the rooftop of the tall building",
    "descend and land next to the red car",
    "go up",
]


def relative_position_bucket(rel, num_buckets=32, max_distance=128):
    from transformers.models.t5.modeling_t5 import T5Attention

    return T5Attention._relative_position_bucket(
        rel, bidirectional=True, num_buckets=num_buckets, max_distance=max_distance
    )


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(SEED)

    tok = Tokenizer(models.Unigram())
    tok.normalizer = normalizers.Sequence(
        [normalizers.NFKC(), normalizers.Replace(" {2,}", " "), normalizers.Strip()]
    )
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="always", split=True)
    tok.decoder = decoders.Metaspace(replacement="\u2581", prepend_scheme="always", split=True)
    trainer = trainers.UnigramTrainer(
        vocab_size=120,
        special_tokens=["<pad>", "</s>", "<unk>"],
        unk_token="<unk>",
        show_progress=False,
    )
    tok.train_from_iterator(CORPUS, trainer=trainer)
    tok.post_processor = processors.TemplateProcessing(
        single="$A </s>", pair="$A </s> $B </s>", special_tokens=[("</s>", 1)]
    )
    assert tok.token_to_id("<pad>") == 0 and tok.token_to_id("</s>") == 1 and tok.token_to_id("<unk>") == 2
    tok.save(str(OUT / "tokenizer.json"))

    cfg = T5Config(
        vocab_size=128,  # >= tokenizer vocab, padded like T5's 32128 > 32100
        d_model=32,
        d_kv=8,
        d_ff=64,
        num_layers=2,
        num_heads=4,
        relative_attention_num_buckets=32,
        relative_attention_max_distance=128,
        dropout_rate=0.0,
        layer_norm_epsilon=1e-6,
        feed_forward_proj="gated-gelu",
        pad_token_id=0,
        eos_token_id=1,
        decoder_start_token_id=0,
    )
    assert tok.get_vocab_size() <= cfg.vocab_size
    model = T5EncoderModel(cfg).eval()
    # Layer-norm weights start at exactly 1.0; perturb them so the test would notice a
    # missing or misnamed norm weight.
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "layer_norm" in name:
                p.add_(0.1 * torch.randn_like(p))
    model.save_pretrained(str(OUT), safe_serialization=True)
    for stray in ("generation_config.json",):
        if (OUT / stray).exists():
            os.remove(OUT / stray)

    tensors = {}
    record = {"sentences": SENTENCES, "ids": []}
    encodings = [tok.encode(s).ids for s in SENTENCES]
    with torch.no_grad():
        for i, ids in enumerate(encodings):
            t = torch.tensor([ids], dtype=torch.int64)
            out = model(input_ids=t, attention_mask=torch.ones_like(t)).last_hidden_state
            tensors[f"single_{i}_ids"] = t
            tensors[f"single_{i}_out"] = out.float().contiguous()
            record["ids"].append(ids)
        lmax = max(len(e) for e in encodings)
        ids = torch.zeros((len(encodings), lmax), dtype=torch.int64)
        mask = torch.zeros((len(encodings), lmax), dtype=torch.int64)
        for i, e in enumerate(encodings):
            ids[i, : len(e)] = torch.tensor(e)
            mask[i, : len(e)] = 1
        out = model(input_ids=ids, attention_mask=mask).last_hidden_state
        tensors["batch_ids"] = ids
        tensors["batch_mask"] = mask
        tensors["batch_out"] = out.float().contiguous()

    rel = torch.arange(-299, 300, dtype=torch.long)  # key - query
    tensors["bucket_rel"] = rel
    tensors["buckets"] = relative_position_bucket(rel).to(torch.int64).contiguous()

    save_file(tensors, str(OUT / "expected.safetensors"))
    with open(OUT / "expected.json", "w") as f:
        json.dump(record, f, indent=1)
        f.write("\n")
    total = sum(p.stat().st_size for p in OUT.iterdir())
    print(f"wrote {OUT} ({total} bytes); token lengths {[len(e) for e in encodings]}")


if __name__ == "__main__":
    main()
