//! Parity of `text::T5TextEncoder` with Hugging Face transformers' `T5EncoderModel`.
//!
//! The fixture in `tests/fixtures/t5_tiny/` is made by `scripts/make_t5_fixture.py`
//! (a tiny random T5 v1.1-style encoder, its tokenizer and reference outputs); this test
//! needs no Python.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use worldfly_model::text::{
    load_t5_dir, pad_batch, t5::relative_position_bucket, TokenizedInstruction,
};

const TOLERANCE: f32 = 1e-4;

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/t5_tiny")
}

fn expected() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture_dir().join("expected.safetensors"), &Device::Cpu)
        .expect("expected.safetensors loads")
}

fn ids_of(t: &Tensor) -> Vec<Vec<u32>> {
    t.to_dtype(DType::U32).unwrap().to_vec2::<u32>().unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn sentences() -> Vec<String> {
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture_dir().join("expected.json")).unwrap(),
    )
    .unwrap();
    json["sentences"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap().to_string())
        .collect()
}

#[test]
fn tokenizer_ids_match_transformers() {
    let (_, _, tok) = load_t5_dir(&fixture_dir(), &Device::Cpu).unwrap();
    let exp = expected();
    for (i, s) in sentences().iter().enumerate() {
        let want = &ids_of(&exp[&format!("single_{i}_ids")])[0];
        let got = tok.encode(s, 250).unwrap();
        assert_eq!(&got.ids, want, "sentence {i}: {s:?}");
        assert!(!got.truncated);
        assert_eq!(got.original_len, want.len());
    }
}

#[test]
fn relative_position_buckets_match_transformers() {
    let exp = expected();
    let rel = exp["bucket_rel"].to_vec1::<i64>().unwrap();
    let want = exp["buckets"].to_vec1::<i64>().unwrap();
    for (r, w) in rel.iter().zip(&want) {
        assert_eq!(
            i64::from(relative_position_bucket(*r, 32, 128)),
            *w,
            "relative position {r}"
        );
    }
}

#[test]
fn unpadded_outputs_match_transformers() {
    let (enc, cfg, _) = load_t5_dir(&fixture_dir(), &Device::Cpu).unwrap();
    assert_eq!(enc.hidden_size(), cfg.d_model);
    let exp = expected();
    let mut worst = 0f32;
    for i in 0..sentences().len() {
        let ids = exp[&format!("single_{i}_ids")]
            .to_dtype(DType::U32)
            .unwrap();
        let mask = Tensor::ones(ids.dims(), DType::F32, &Device::Cpu).unwrap();
        let out = enc.forward(&ids, &mask).unwrap();
        let err = max_abs_diff(&out, &exp[&format!("single_{i}_out")]);
        println!(
            "sentence {i} (len {}): max abs error {err:e}",
            ids.dim(1).unwrap()
        );
        worst = worst.max(err);
    }
    println!("unpadded: max abs error {worst:e}");
    assert!(worst <= TOLERANCE, "max abs error {worst} > {TOLERANCE}");
}

#[test]
fn padded_batch_matches_transformers_at_real_positions() {
    let (enc, _, tok) = load_t5_dir(&fixture_dir(), &Device::Cpu).unwrap();
    let exp = expected();
    // Build the batch with our own tokenizer and pad_batch: it must reproduce the
    // fixture's ids and mask exactly.
    let batch: Vec<TokenizedInstruction> = sentences()
        .iter()
        .map(|s| tok.encode(s, 250).unwrap())
        .collect();
    let (ids, mask) = pad_batch(&batch, tok.pad_id(), &Device::Cpu).unwrap();
    assert_eq!(ids_of(&ids), ids_of(&exp["batch_ids"]));
    assert_eq!(
        mask.to_vec2::<f32>().unwrap(),
        exp["batch_mask"]
            .to_dtype(DType::F32)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()
    );
    let out = enc.forward(&ids, &mask).unwrap();
    let want = &exp["batch_out"];
    let mut worst = 0f32;
    for (i, t) in batch.iter().enumerate() {
        let n = t.ids.len();
        let got_i = out.get(i).unwrap().narrow(0, 0, n).unwrap();
        let want_i = want.get(i).unwrap().narrow(0, 0, n).unwrap();
        worst = worst.max(max_abs_diff(&got_i, &want_i));
        // The padded batch's real positions must also match the sentence alone.
        let single = exp[&format!("single_{i}_out")].get(0).unwrap();
        worst = worst.max(max_abs_diff(&got_i, &single));
    }
    println!("batched with padding: max abs error {worst:e}");
    assert!(worst <= TOLERANCE, "max abs error {worst} > {TOLERANCE}");
}

#[test]
fn encode_instructions_matches_transformers_batch() {
    let (enc, _, tok) = load_t5_dir(&fixture_dir(), &Device::Cpu).unwrap();
    let exp = expected();
    let texts = sentences();
    let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
    let encoded = worldfly_model::text::encode_instructions(&enc, &tok, &refs, 250).unwrap();
    assert_eq!(encoded.hidden.dims(), exp["batch_out"].dims());
    let m = encoded.mask.unsqueeze(2).unwrap();
    let got = encoded.hidden.broadcast_mul(&m).unwrap();
    let want = exp["batch_out"].broadcast_mul(&m).unwrap();
    assert!(max_abs_diff(&got, &want) <= TOLERANCE);
    // A truncated instruction still ends with the EOS and is reported.
    let short = worldfly_model::text::encode_instructions(&enc, &tok, &refs[1..2], 8).unwrap();
    assert!(short.tokenized[0].truncated);
    assert_eq!(short.hidden.dims(), &[1, 8, 32]);
    assert_eq!(*short.tokenized[0].ids.last().unwrap(), tok.eos_id());
}

#[test]
fn loading_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let err = load_t5_dir(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("config.json"), "{err}");

    // config and tokenizer present, weights missing.
    for f in ["config.json", "tokenizer.json"] {
        std::fs::copy(fixture_dir().join(f), dir.path().join(f)).unwrap();
    }
    let err = load_t5_dir(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("model.safetensors"), "{err}");

    // An encoder vocabulary smaller than the tokenizer's is refused.
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("config.json")).unwrap())
            .unwrap();
    cfg["vocab_size"] = serde_json::json!(16);
    std::fs::write(dir.path().join("config.json"), cfg.to_string()).unwrap();
    let err = load_t5_dir(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("vocab_size is 16"), "{err}");

    // A weight of the wrong shape is a checkpoint error, not a panic.
    cfg["vocab_size"] = serde_json::json!(128);
    cfg["d_model"] = serde_json::json!(48);
    std::fs::write(dir.path().join("config.json"), cfg.to_string()).unwrap();
    std::fs::copy(
        fixture_dir().join("model.safetensors"),
        dir.path().join("model.safetensors"),
    )
    .unwrap();
    let err = load_t5_dir(dir.path(), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("checkpoint"), "{err}");
}

#[test]
fn bf16_weights_run_and_stay_close() {
    let (enc, _, _) =
        worldfly_model::text::load_t5_dir_with_dtype(&fixture_dir(), &Device::Cpu, DType::BF16)
            .unwrap();
    let exp = expected();
    let ids = exp["batch_ids"].to_dtype(DType::U32).unwrap();
    let mask = exp["batch_mask"].to_dtype(DType::F32).unwrap();
    let out = enc.forward(&ids, &mask).unwrap();
    assert_eq!(out.dtype(), DType::F32);
    let m = mask.unsqueeze(2).unwrap();
    let err = max_abs_diff(
        &out.broadcast_mul(&m).unwrap(),
        &exp["batch_out"].broadcast_mul(&m).unwrap(),
    );
    println!("bf16 weights: max abs error {err:e}");
    assert!(err < 0.1, "bf16 error {err}");
}
