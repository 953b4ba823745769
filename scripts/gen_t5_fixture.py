#!/usr/bin/env python3
"""Generate the T5 v1.1 encoder parity fixture in tests/fixtures/t5/ (see its README.md).

Runs offline on CPU: a tiny SentencePiece unigram model trained here stands in for T5's
spiece.model (T5 layout: <pad>=0, </s>=1, <unk>=2, no <s>, extra ids at the end), a tiny random
transformers `T5EncoderModel` (T5 v1.1: gated-GELU FFN, one relative-attention bias table in
block 0) stands in for google/t5-v1_1-xxl. The outputs are what GE-Act's `_encode_prompt`
(utils/data_utils.py) computes: the tokenizer call with padding="max_length", max_length=128,
truncation=True, add_special_tokens=True, then `text_encoder(input_ids)[0]` *without* the
attention mask. The masked call (`text_encoder(input_ids, attention_mask=mask)`) is stored too.

Usage (a venv outside the repo with torch, transformers, sentencepiece, protobuf, safetensors):
    /work/venv-ref/bin/python scripts/gen_t5_fixture.py [--out tests/fixtures/t5]
"""

import argparse
import hashlib
import io
import json
import os
import tempfile

import sentencepiece as spm
import torch
import transformers
import tokenizers
from safetensors.torch import save_file
from transformers import T5Config, T5EncoderModel, T5TokenizerFast
from transformers.models.t5 import modeling_t5

SEED = 20250611
MAX_LEN = 128
EXTRA_IDS = 8

# Training text for the tiny SentencePiece model (robot instructions, LIBERO/CALVIN style).
CORPUS = [
    "put the black bowl on the plate",
    "pick up the alphabet soup and place it in the basket",
    "open the top drawer and put the bowl inside",
    "turn on the stove and put the moka pot on it",
    "put both the cream cheese box and the butter in the basket",
    "pick up the book and place it in the back compartment of the caddy",
    "close the microwave",
    "push the red block to the left",
    "lift the blue block from the table",
    "rotate the pink block to the right",
    "slide the door to the left",
    "open the drawer",
    "stack the blocks",
    "place the pink block in the slider",
    "put the white mug on the left plate and put the yellow and white mug on the right plate",
    "pick up the ketchup and place it in the basket",
    "put the wine bottle on top of the cabinet",
    "put the cream cheese in the bowl",
    "turn off the light bulb",
    "grasp the green cup, move it to the shelf, then release it gently",
]

PROMPTS = {
    # GE-Act's unconditional caption (ge_trainer.py: get_text_conditions(..., prompt="")).
    "empty": [""],
    "single": ["put the black bowl on the plate"],
    # a batch with different lengths: padding; punctuation, capitals, digits, extra spaces
    "batch": [
        "Pick up the alphabet soup and place it in the basket.",
        "open the top drawer",
        "put  the   white mug on plate 2, then close the microwave!",
        "turn on the stove",
    ],
    # longer than max_length: truncated to 127 tokens + </s>
    "long": [
        " and ".join(CORPUS[:12]) + ", " + " then ".join(CORPUS[12:]),
    ],
}


def train_spm(tmp: str) -> str:
    corpus = os.path.join(tmp, "corpus.txt")
    with open(corpus, "w") as f:
        for line in CORPUS * 4:
            f.write(line + "\n")
    prefix = os.path.join(tmp, "spiece")
    spm.SentencePieceTrainer.train(
        input=corpus,
        model_prefix=prefix,
        vocab_size=90,
        model_type="unigram",
        pad_id=0,
        eos_id=1,
        unk_id=2,
        bos_id=-1,
        character_coverage=1.0,
        normalization_rule_name="nmt_nfkc",
        seed_sentencepiece_size=1000,
        num_threads=1,
        minloglevel=2,
    )
    return prefix + ".model"


def eager_attention_4_51(module, query, key, value, attention_mask, scaling=None, dropout=0.0,
                         position_bias=None, **kwargs):
    """T5 attention as transformers 4.51.3 (GE-Act's pin) computes it: no scaling, bias and mask
    added in the input dtype, softmax in float32 then cast back (5.x's eager path runs the
    softmax in the input dtype, which changes bf16 results)."""
    scores = torch.matmul(query, key.transpose(2, 3))
    if position_bias is not None:
        scores = scores + position_bias
    if attention_mask is not None:
        scores = scores + attention_mask
    attn = torch.nn.functional.softmax(scores.float(), dim=-1).type_as(scores)
    out = torch.matmul(attn, value).transpose(1, 2).contiguous()
    return out, attn


def randomize(model: torch.nn.Module, gen: torch.Generator) -> None:
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "layer_norm" in name:
                p.copy_(1.0 + 0.2 * (2 * torch.rand(p.shape, generator=gen) - 1))
            elif "relative_attention_bias" in name:
                p.copy_(torch.randn(p.shape, generator=gen))
            elif name == "shared.weight":
                p.copy_(torch.randn(p.shape, generator=gen))
            else:
                fan_in = p.shape[-1]
                p.copy_(torch.randn(p.shape, generator=gen) * fan_in**-0.5)


def xxl_keys() -> dict:
    cfg = T5Config(
        vocab_size=32128,
        d_model=4096,
        d_kv=64,
        d_ff=10240,
        num_layers=24,
        num_heads=64,
        relative_attention_num_buckets=32,
        relative_attention_max_distance=128,
        feed_forward_proj="gated-gelu",
        layer_norm_epsilon=1e-6,
        tie_word_embeddings=False,
    )
    with torch.device("meta"):
        m = T5EncoderModel(cfg)
    sd = m.state_dict()
    return {
        "config": "google/t5-v1_1-xxl encoder (T5EncoderModel, transformers %s)"
        % transformers.__version__,
        "num_params": sum(p.numel() for p in m.parameters()),
        "tensors": [[k, list(v.shape)] for k, v in sd.items()],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="tests/fixtures/t5")
    args = ap.parse_args()
    tiny = os.path.join(args.out, "tiny")
    os.makedirs(tiny, exist_ok=True)
    torch.manual_seed(SEED)
    gen = torch.Generator().manual_seed(SEED)

    # 1. Tokenizer: spiece.model -> T5TokenizerFast -> tokenizer.json (the conversion the
    #    error message of the Rust side tells users to run on LTX-Video's tokenizer/).
    with tempfile.TemporaryDirectory() as tmp:
        sp_path = train_spm(tmp)
        sp = spm.SentencePieceProcessor(model_file=sp_path)
        assert sp.get_piece_size() == 90
        with open(sp_path, "rb") as f:
            spiece_bytes = f.read()
    # LTX-Video's tokenizer/ layout: spiece.model (+ configs), no tokenizer.json.
    for old in os.listdir(tiny):
        os.remove(os.path.join(tiny, old))
    with open(os.path.join(tiny, "spiece.model"), "wb") as f:
        f.write(spiece_bytes)
    tok = T5TokenizerFast.from_pretrained(tiny, extra_ids=EXTRA_IDS, model_max_length=MAX_LEN)
    tok.save_pretrained(tiny)
    os.remove(os.path.join(tiny, "spiece.model"))  # not needed by the Rust side; 240 KB
    for extra in ["special_tokens_map.json", "added_tokens.json"]:
        p = os.path.join(tiny, extra)
        if os.path.exists(p):
            os.remove(p)
    tok = T5TokenizerFast.from_pretrained(tiny)
    n_tok = len(tok)
    assert tok.pad_token_id == 0 and tok.eos_token_id == 1 and tok.unk_token_id == 2
    vocab = n_tok + 8  # spare embedding rows, as t5-v1_1-xxl (32128 rows, 32100 tokens)

    # 2. Model.
    cfg = T5Config(
        vocab_size=vocab,
        d_model=32,
        d_kv=8,
        d_ff=64,
        num_layers=3,
        num_heads=4,
        relative_attention_num_buckets=32,
        relative_attention_max_distance=128,
        feed_forward_proj="gated-gelu",
        layer_norm_epsilon=1e-6,
        dropout_rate=0.0,
        tie_word_embeddings=False,
    )
    modeling_t5.eager_attention_forward = eager_attention_4_51
    cfg._attn_implementation = "eager"
    model = T5EncoderModel(cfg).eval()
    randomize(model, gen)
    model.save_pretrained(tiny, safe_serialization=True)
    with open(os.path.join(tiny, "config.json")) as f:
        saved_cfg = json.load(f)

    # 3. Cases.
    tensors = {}
    meta = {"seed": SEED, "max_len": MAX_LEN, "cases": {}}
    bf16 = T5EncoderModel.from_pretrained(
        tiny, dtype=torch.bfloat16, attn_implementation="eager"
    ).eval()
    assert bf16.config._attn_implementation == "eager"
    assert model.config._attn_implementation == "eager"
    for case, prompts in PROMPTS.items():
        t = tok(
            prompts,
            padding="max_length",
            max_length=MAX_LEN,
            truncation=True,
            add_special_tokens=True,
            return_tensors="pt",
        )
        ids, mask = t.input_ids, t.attention_mask
        untrunc = tok(prompts, add_special_tokens=True).input_ids
        # The slow T5Tokenizer GE-Act uses (transformers 4.51) is sentencepiece + </s>.
        for i, p in enumerate(prompts):
            sp_ids = sp.encode(p) + [1]
            if len(sp_ids) > MAX_LEN:
                sp_ids = sp_ids[: MAX_LEN - 1] + [1]
            got = ids[i][mask[i].bool()].tolist()
            assert got == sp_ids, (p, got, sp_ids)
        with torch.no_grad():
            unmasked = model(input_ids=ids).last_hidden_state
            masked = model(input_ids=ids, attention_mask=mask).last_hidden_state
            unmasked_bf16 = bf16(input_ids=ids).last_hidden_state.float()
        tensors[f"{case}.input_ids"] = ids.to(torch.int64).contiguous()
        tensors[f"{case}.attention_mask"] = mask.to(torch.int64).contiguous()
        tensors[f"{case}.states"] = unmasked.contiguous()
        tensors[f"{case}.masked_last_hidden_state"] = masked.contiguous()
        tensors[f"{case}.states_bf16"] = unmasked_bf16.contiguous()
        meta["cases"][case] = {
            "prompts": prompts,
            "n_valid": mask.sum(1).tolist(),
            "n_before_truncation": [len(u) for u in untrunc],
            "pieces": [tok.convert_ids_to_tokens(ids[i][mask[i].bool()]) for i in range(len(prompts))],
            "sha256": [hashlib.sha256(p.encode()).hexdigest() for p in prompts],
            "bf16_vs_f32_max_abs": (unmasked_bf16 - unmasked).abs().max().item(),
            "masked_vs_unmasked_max_abs": (masked - unmasked).abs().max().item(),
        }
    save_file(tensors, os.path.join(args.out, "encode.safetensors"))
    meta["versions"] = {
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "tokenizers": tokenizers.__version__,
        "sentencepiece": spm.__version__,
    }
    meta["tokenizer_size"] = n_tok
    meta["config"] = {k: saved_cfg[k] for k in ["vocab_size", "d_model", "d_kv", "d_ff", "num_layers", "num_heads"]}
    with open(os.path.join(args.out, "encode.json"), "w") as f:
        json.dump(meta, f, indent=1, ensure_ascii=False)
        f.write("\n")
    with open(os.path.join(args.out, "t5_v1_1_xxl_keys.json"), "w") as f:
        json.dump(xxl_keys(), f, indent=0)
        f.write("\n")
    print(json.dumps({c: {k: v for k, v in m.items() if k.endswith("max_abs") or k == "n_valid"} for c, m in meta["cases"].items()}, indent=1))


if __name__ == "__main__":
    main()
