//! Instruction tokenizer: training, save/load, truncation, padding, errors.

use candle_core::Device;
use worldfly_model::text::{pad_batch, InstructionTokenizer, TextError, TokenizedInstruction, TokenizerModel};

fn corpus() -> Vec<String> {
    let actions = [
        "fly forward",
        "turn left",
        "turn right",
        "go up",
        "go down",
        "land",
        "ascend",
        "descend slowly",
    ];
    let places = [
        "the red building",
        "the second intersection",
        "the tall tower",
        "the blue car",
        "the park entrance",
        "the river bank",
        "the bridge",
        "the white house with the green door",
    ];
    let mut out = Vec::new();
    for (i, a) in actions.iter().enumerate() {
        for (j, p) in places.iter().enumerate() {
            let link = ["until you reach", "towards", "and stop at", "next to"][(i + j) % 4];
            out.push(format!("{a} {link} {p}"));
        }
    }
    out
}

#[test]
fn trained_tokenizer_has_t5_special_ids_and_round_trips_through_a_file() {
    let tok = InstructionTokenizer::train(&corpus(), 200, 7).unwrap();
    assert_eq!(tok.pad_id(), 0);
    assert_eq!(tok.eos_id(), 1);
    assert_eq!(tok.inner().token_to_id("<unk>"), Some(2));
    assert!(tok.vocab_size() <= 200, "vocab {}", tok.vocab_size());
    assert!(tok.vocab_size() > 30, "vocab {}", tok.vocab_size());

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tokenizer.json");
    tok.save(&path).unwrap();
    // No temporary left next to the file.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names, vec!["tokenizer.json".to_string()]);

    let loaded = InstructionTokenizer::from_file(&path).unwrap();
    assert_eq!(loaded.vocab_size(), tok.vocab_size());
    for s in corpus().iter().take(10).chain(std::iter::once(
        &"an unseen sentence, with punctuation!".to_string(),
    )) {
        let a = tok.encode(s, 64).unwrap();
        let b = loaded.encode(s, 64).unwrap();
        assert_eq!(a, b, "{s:?}");
        assert_eq!(*a.ids.last().unwrap(), 1, "ends with </s>");
        assert!(
            !a.ids[..a.ids.len() - 1].contains(&0),
            "no <pad> inside {s:?}"
        );
    }
    // The post-processor appends </s> for HF users too.
    let hf = loaded.inner().encode("fly forward", true).unwrap();
    assert_eq!(
        hf.get_ids(),
        tok.encode("fly forward", 64).unwrap().ids.as_slice()
    );
}

#[test]
fn training_is_deterministic_for_a_corpus_and_seed() {
    let a = InstructionTokenizer::train(&corpus(), 150, 3).unwrap();
    let b = InstructionTokenizer::train(&corpus(), 150, 3).unwrap();
    let mut reversed = corpus();
    reversed.reverse();
    let c = InstructionTokenizer::train(&reversed, 150, 3).unwrap();
    let ja = a.inner().to_string(false).unwrap();
    // Printed so that runs in separate processes (different hash seeds) can be compared.
    use sha2::Digest;
    println!(
        "trained tokenizer sha256 {}",
        hex::encode(sha2::Sha256::digest(ja.as_bytes()))
    );
    assert_eq!(ja, b.inner().to_string(false).unwrap());
    assert_eq!(
        ja,
        c.inner().to_string(false).unwrap(),
        "caller's order must not matter"
    );
}

#[test]
fn truncation_keeps_eos_and_reports_it() {
    let tok = InstructionTokenizer::train(&corpus(), 200, 1).unwrap();
    let text = "fly forward until you reach the white house with the green door";
    let full = tok.encode(text, 250).unwrap();
    assert!(!full.truncated);
    assert_eq!(full.original_len, full.ids.len());
    assert!(full.ids.len() > 6);

    let cut = tok.encode(text, 5).unwrap();
    assert!(cut.truncated);
    assert_eq!(cut.ids.len(), 5);
    assert_eq!(cut.original_len, full.ids.len());
    assert_eq!(*cut.ids.last().unwrap(), tok.eos_id());
    assert_eq!(
        &cut.ids[..4],
        &full.ids[..4],
        "keeps the head of the instruction"
    );

    // Exactly fitting is not truncation.
    let exact = tok.encode(text, full.ids.len()).unwrap();
    assert!(!exact.truncated);
    assert_eq!(exact.ids, full.ids);
}

#[test]
fn empty_inputs_are_errors_naming_the_field() {
    let tok = InstructionTokenizer::train(&corpus(), 120, 1).unwrap();
    for text in ["", "   \t\n"] {
        match tok.encode(text, 16) {
            Err(TextError::EmptyInput { field }) => assert_eq!(field, "instruction"),
            other => panic!("{text:?}: expected EmptyInput, got {other:?}"),
        }
    }
    let err = tok.encode("fly", 1).unwrap_err();
    assert!(err.to_string().contains("max_tokens"), "{err}");
    match InstructionTokenizer::train(&[" ".to_string()], 100, 0) {
        Err(TextError::EmptyInput { field }) => assert_eq!(field, "corpus"),
        other => panic!("expected EmptyInput, got {other:?}"),
    }
    let missing =
        InstructionTokenizer::from_file(std::path::Path::new("/nonexistent/tokenizer.json"))
            .unwrap_err();
    assert!(
        missing.to_string().contains("/nonexistent/tokenizer.json"),
        "{missing}"
    );
}

#[test]
fn pad_batch_pads_to_longest_with_mask() {
    let batch = vec![
        TokenizedInstruction {
            ids: vec![5, 6, 1],
            truncated: false,
            original_len: 3,
        },
        TokenizedInstruction {
            ids: vec![7, 1],
            truncated: false,
            original_len: 2,
        },
    ];
    let (ids, mask) = pad_batch(&batch, 0, &Device::Cpu).unwrap();
    assert_eq!(
        ids.to_vec2::<u32>().unwrap(),
        vec![vec![5, 6, 1], vec![7, 1, 0]]
    );
    assert_eq!(
        mask.to_vec2::<f32>().unwrap(),
        vec![vec![1., 1., 1.], vec![1., 1., 0.]]
    );
    assert!(matches!(
        pad_batch(&[], 0, &Device::Cpu),
        Err(TextError::EmptyInput { field: "batch" })
    ));
}

/// The guard against the Unigram trainer's failure on templated corpora
/// (pieces seeded from distinct words only: "intersection" came out as
/// letters): every word of this corpus is frequent, so with room in the
/// vocabulary each must be one token, and punctuation its own token.
#[test]
fn frequent_words_of_a_templated_corpus_are_single_tokens() {
    let mut corpus = corpus();
    corpus.push("turn left, then stop at the bridge.".to_string());
    let tok = InstructionTokenizer::train(&corpus, 400, 0).unwrap();
    let enc = tok.encode("fly forward until you reach the second intersection", 64).unwrap();
    // 8 words + EOS.
    assert_eq!(enc.ids.len(), 9, "{:?}", tok.inner().encode("fly forward until you reach the second intersection", false).unwrap().get_tokens());
    let enc = tok.encode("turn left, then stop at the bridge.", 64).unwrap();
    // 7 words + 2 punctuation marks + EOS.
    assert_eq!(enc.ids.len(), 10, "{:?}", tok.inner().encode("turn left, then stop at the bridge.", false).unwrap().get_tokens());
}

/// The Unigram model (kept to reproduce the bundled model's tokenizer)
/// still trains deterministically with T5's special ids, and shows the
/// failure the default BPE avoids.
#[test]
fn unigram_model_is_deterministic_and_splits_rare_words() {
    let a = InstructionTokenizer::train_with(TokenizerModel::Unigram, &corpus(), 150, 3).unwrap();
    let b = InstructionTokenizer::train_with(TokenizerModel::Unigram, &corpus(), 150, 3).unwrap();
    assert_eq!(a.inner().to_string(false).unwrap(), b.inner().to_string(false).unwrap());
    assert_eq!((a.pad_id(), a.eos_id()), (0, 1));
    let enc = a.encode("fly forward until you reach the second intersection", 64).unwrap();
    assert!(enc.ids.len() > 9, "Unigram now keeps whole words: drop the BPE rationale");
    assert_eq!("unigram".parse::<TokenizerModel>().unwrap(), TokenizerModel::Unigram);
    let err = "wordpiece".parse::<TokenizerModel>().unwrap_err().to_string();
    assert!(err.contains("tokenizer") && err.contains("wordpiece"), "{err}");
}
