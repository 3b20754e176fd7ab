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
