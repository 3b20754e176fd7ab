//! T5 text encoder: trainability (every Var gets a gradient), padding mask, config I/O.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use worldfly_model::text::{FeedForwardProj, T5Config, T5TextEncoder};

fn build(cfg: &T5Config) -> (VarMap, T5TextEncoder) {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let enc = T5TextEncoder::new(cfg, vb.pp("text")).unwrap();
    (varmap, enc)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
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

fn check_every_var_gets_a_gradient(cfg: &T5Config) {
    let (varmap, enc) = build(cfg);
    // A padded batch of two, lengths 6 and 4 (a long enough one to use several buckets).
    let ids = Tensor::new(
        &[[5u32, 17, 9, 33, 2, 1], [8, 40, 3, 1, 0, 0]],
        &Device::Cpu,
    )
    .unwrap();
    let mask = Tensor::new(
        &[[1f32, 1., 1., 1., 1., 1.], [1., 1., 1., 1., 0., 0.]],
        &Device::Cpu,
    )
    .unwrap();
    let out = enc.forward(&ids, &mask).unwrap();
    assert_eq!(out.dims(), &[2, 6, cfg.d_model]);
    // A random linear read-out: the RMS-normed output's plain sum of squares would
    // be nearly scale-invariant and a weak probe.
    let probe = Tensor::randn(0f32, 1., out.dims(), &Device::Cpu).unwrap();
    let loss = (out * probe)
        .unwrap()
        .broadcast_mul(&mask.unsqueeze(2).unwrap())
        .unwrap()
        .sum_all()
        .unwrap();
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap();
    let expected_vars = 2
        + cfg.num_layers
            * (4 + 2
                + if cfg.feed_forward_proj.is_gated() {
                    3
                } else {
                    2
                })
        + 1;
    assert_eq!(
        vars.len(),
        expected_vars,
        "names: {:?}",
        vars.keys().collect::<Vec<_>>()
    );
    let mut names: Vec<(&String, &Var)> = vars.iter().collect();
    names.sort_by(|a, b| a.0.cmp(b.0));
    for (name, var) in names {
        let g = grads
            .get(var)
            .unwrap_or_else(|| panic!("{name}: no gradient (fused op on the path?)"));
        let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
        assert!(
            g.iter().all(|x| x.is_finite()),
            "{name}: non-finite gradient"
        );
        let norm: f32 = g.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!(norm > 0.0, "{name}: zero gradient");
    }
}

#[test]
fn every_var_of_a_gated_encoder_gets_a_finite_nonzero_gradient() {
    check_every_var_gets_a_gradient(&T5Config::tiny());
}

#[test]
fn every_var_of_a_relu_encoder_gets_a_finite_nonzero_gradient() {
    let cfg = T5Config {
        feed_forward_proj: FeedForwardProj::Relu,
        ..T5Config::tiny()
    };
    check_every_var_gets_a_gradient(&cfg);
}

#[test]
fn var_names_are_those_of_hf_t5_encoder() {
    let (varmap, _) = build(&T5Config::tiny());
    let vars = varmap.data().lock().unwrap();
    for name in [
        "text.shared.weight",
        "text.encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight",
        "text.encoder.block.1.layer.0.SelfAttention.q.weight",
        "text.encoder.block.1.layer.0.layer_norm.weight",
        "text.encoder.block.1.layer.1.DenseReluDense.wi_0.weight",
        "text.encoder.block.1.layer.1.DenseReluDense.wi_1.weight",
        "text.encoder.block.1.layer.1.DenseReluDense.wo.weight",
        "text.encoder.final_layer_norm.weight",
    ] {
        assert!(vars.contains_key(name), "missing {name}");
    }
    assert!(!vars
        .contains_key("text.encoder.block.1.layer.0.SelfAttention.relative_attention_bias.weight"));
    // Layer norms start at one, as in transformers.
    let ln = vars["text.encoder.final_layer_norm.weight"]
        .as_tensor()
        .to_vec1::<f32>()
        .unwrap();
    assert!(ln.iter().all(|&w| w == 1.0));
}

#[test]
fn extra_padding_does_not_change_real_tokens() {
    let (_, enc) = build(&T5Config::tiny());
    let dev = Device::Cpu;
    let real = [5u32, 17, 9, 33, 2, 1];
    let alone = enc
        .forward(
            &Tensor::new(&[real], &dev).unwrap(),
            &Tensor::ones((1, 6), DType::F32, &dev).unwrap(),
        )
        .unwrap();

    // The same sentence padded to 15 (pad id 0), next to a longer, different row.
    let mut padded = real.to_vec();
    padded.resize(15, 0);
    let other: Vec<u32> = (3..18).collect();
    let ids = Tensor::new(vec![padded, other], &dev).unwrap();
    let mut mask_row = vec![1f32; 6];
    mask_row.resize(15, 0.0);
    let mask = Tensor::new(vec![mask_row, vec![1f32; 15]], &dev).unwrap();
    let batched = enc.forward(&ids, &mask).unwrap();
    let got = batched.get(0).unwrap().narrow(0, 0, 6).unwrap();
    let err = max_abs_diff(&got, &alone.get(0).unwrap());
    assert!(err < 1e-5, "padding changed real tokens by {err}");

    // Control: without the mask the padding does leak in, so the check above can fail.
    let unmasked = enc
        .forward(&ids, &Tensor::ones((2, 15), DType::F32, &dev).unwrap())
        .unwrap();
    let leak = max_abs_diff(
        &unmasked.get(0).unwrap().narrow(0, 0, 6).unwrap(),
        &alone.get(0).unwrap(),
    );
    assert!(
        leak > 1e-3,
        "control: unmasked padding should change outputs, changed by {leak}"
    );
}

#[test]
fn mismatched_mask_shape_is_an_error() {
    let (_, enc) = build(&T5Config::tiny());
    let ids = Tensor::new(&[[5u32, 1]], &Device::Cpu).unwrap();
    let mask = Tensor::ones((1, 3), DType::F32, &Device::Cpu).unwrap();
    let err = enc.forward(&ids, &mask).unwrap_err();
    assert!(err.to_string().contains("attention_mask"), "{err}");
}

#[test]
fn config_reads_hf_json_and_ignores_unknown_fields() {
    let json = r#"{
        "architectures": ["T5ForConditionalGeneration"], "d_ff": 10240, "d_kv": 64, "d_model": 4096,
        "decoder_start_token_id": 0, "dense_act_fn": "gelu_new", "dropout_rate": 0.1,
        "eos_token_id": 1, "feed_forward_proj": "gated-gelu", "initializer_factor": 1.0,
        "is_encoder_decoder": true, "is_gated_act": true, "layer_norm_epsilon": 1e-06,
        "model_type": "t5", "num_decoder_layers": 24, "num_heads": 64, "num_layers": 24,
        "output_past": true, "pad_token_id": 0, "relative_attention_max_distance": 128,
        "relative_attention_num_buckets": 32, "tie_word_embeddings": false,
        "torch_dtype": "float32", "transformers_version": "4.23.1", "use_cache": true,
        "vocab_size": 32128
    }"#;
    let cfg: T5Config = serde_json::from_str(json).unwrap();
    assert_eq!(cfg, T5Config::v1_1_xxl());
    // Round trip through our own serialisation.
    let back: T5Config =
        serde_json::from_str(&serde_json::to_string(&T5Config::small()).unwrap()).unwrap();
    assert_eq!(back, T5Config::small());
    // An unknown activation is a clear error.
    let bad = json.replace("\"gated-gelu\"", "\"gated-swish\"");
    let err = serde_json::from_str::<T5Config>(&bad).unwrap_err();
    assert!(err.to_string().contains("gated-swish"), "{err}");
}

#[test]
fn preset_parameter_counts_match_built_models() {
    for cfg in [T5Config::tiny(), T5Config::small()] {
        let (varmap, enc) = build(&cfg);
        let n: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
        assert_eq!(n, cfg.num_parameters());
        assert_eq!(enc.hidden_size(), cfg.d_model);
    }
    // T5 v1.1 XXL encoder: about 4.76 B parameters (embedding included).
    let xxl = T5Config::v1_1_xxl().num_parameters();
    assert!((4_700_000_000..4_800_000_000).contains(&xxl), "{xxl}");
}

#[test]
fn dropout_applies_only_in_training_and_keeps_gradients() {
    let cfg = T5Config {
        dropout_rate: 0.2,
        ..T5Config::tiny()
    };
    let (varmap, enc) = build(&cfg);
    let dev = Device::Cpu;
    let ids = Tensor::new(&[[5u32, 17, 9, 1]], &dev).unwrap();
    let mask = Tensor::ones((1, 4), DType::F32, &dev).unwrap();
    let eval = enc.forward(&ids, &mask).unwrap();
    let eval_t = enc.forward_t(&ids, &mask, false).unwrap();
    assert_eq!(max_abs_diff(&eval, &eval_t), 0.0);
    let train = enc.forward_t(&ids, &mask, true).unwrap();
    assert!(max_abs_diff(&eval, &train) > 1e-3, "dropout had no effect");
    let grads = train.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    for var in varmap.all_vars() {
        let g = grads.get(&var).expect("gradient through dropout");
        let g = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(g.iter().all(|x| x.is_finite()));
    }
}

/// Timing of the `small` preset's encoder (run with `--ignored --nocapture`): it runs
/// once per plan request and once per training step, so it must stay cheap.
#[test]
#[ignore]
fn small_preset_timing() {
    let cfg = T5Config::small();
    let (varmap, enc) = build(&cfg);
    let dev = Device::Cpu;
    let (b, l) = (8usize, 40usize);
    let ids: Vec<u32> = (0..b * l)
        .map(|i| (i * 7919 % (cfg.vocab_size - 3) + 3) as u32)
        .collect();
    let ids = Tensor::from_vec(ids, (b, l), &dev).unwrap();
    let mask = Tensor::ones((b, l), DType::F32, &dev).unwrap();
    let _ = enc.forward(&ids, &mask).unwrap();
    let n = 10;
    let t = std::time::Instant::now();
    for _ in 0..n {
        let _ = enc.forward(&ids, &mask).unwrap();
    }
    let fwd = t.elapsed().as_secs_f64() / n as f64;
    let t = std::time::Instant::now();
    for _ in 0..n {
        let out = enc.forward_t(&ids, &mask, true).unwrap();
        let _ = out.sqr().unwrap().mean_all().unwrap().backward().unwrap();
    }
    let fb = t.elapsed().as_secs_f64() / n as f64;
    let params: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
    println!(
        "small T5 ({params} params), batch {b}x{l}: forward {:.2} ms, forward+backward {:.2} ms",
        fwd * 1e3,
        fb * 1e3
    );
}
