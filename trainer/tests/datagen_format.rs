//! The trainer reads exactly what `sim-client datagen` writes: records built
//! from sim-client's own `OpenFlyEpisode` type (so a renamed field fails
//! here), frames at `images/{id}/{k:03}.png`, index `{split}.json`.

use worldfly_sim::datagen::OpenFlyEpisode;
use worldfly_sim::episodes::Split;
use worldfly_proto::action::Primitive;
use worldfly_trainer::data::Dataset;

/// An episode record as datagen writes it (frames are written by [`write_dataset`]).
fn record(id: &str, actions: &[usize], expert_from: usize) -> OpenFlyEpisode {
    OpenFlyEpisode {
        id: id.into(),
        image_path: format!("images/{id}"),
        gpt_instruction: "Turn left at the crossing, then fly 6 m and stop.".into(),
        action: actions.to_vec(),
        index_list: (0..actions.len()).map(|k| k.to_string()).collect(),
        pos: vec![[0.0, 0.0, 8.0]; actions.len()],
        yaw: vec![0.0; actions.len()],
        map: "canyon-a".into(),
        intersection: 3,
        split: Split::Train,
        goal: [0.0, 9.0, 8.0],
        expert_length: 9.0,
        expert_from,
    }
}

/// `dir/train.json` and one 224x224 PNG per step (red = 40 k).
fn write_dataset(dir: &std::path::Path, records: &[OpenFlyEpisode]) {
    for rec in records {
        let folder = dir.join(&rec.image_path);
        std::fs::create_dir_all(&folder).expect("mkdir");
        for k in 0..rec.action.len() {
            image::RgbImage::from_pixel(224, 224, image::Rgb([k as u8 * 40, 0, 0])).save(folder.join(format!("{k:03}.png"))).expect("png");
        }
    }
    std::fs::write(dir.join("train.json"), serde_json::to_vec(records).expect("json")).expect("write");
}

/// `sim-client takeover` episodes: samples start at `expert_from`, their
/// history reaches back into the policy's steps; datasets join with frames
/// numbered on; an `expert_from` outside the episode is refused by name.
#[test]
fn takeover_episodes_sample_from_the_expert_and_datasets_join() {
    let (a, b) = (tempfile::tempdir().expect("tempdir"), tempfile::tempdir().expect("tempdir"));
    write_dataset(a.path(), &[record("train-0000", &[1, 2, 8, 0], 0)]);
    write_dataset(b.path(), &[record("train-0000-t002", &[1, 1, 3, 9, 0], 2)]);
    let takeover = Dataset::load(b.path()).expect("takeover dataset");
    let starts: Vec<u32> = takeover.samples().iter().map(|s| s.t).collect();
    assert_eq!(starts, vec![2, 3, 4], "the policy's steps 0 and 1 are not samples");
    let first = takeover.parts(takeover.samples()[0], 3, 4).expect("parts");
    assert_eq!(first.history, vec![0, 1, 2], "the history is the policy's flight");
    assert_eq!(first.actions, vec![Primitive::TurnRight30, Primitive::Forward9m, Primitive::Stop, Primitive::Stop]);

    let mut joined = Dataset::load(a.path()).expect("dataset");
    let fingerprint = joined.fingerprint.clone();
    joined.append(takeover);
    assert_eq!(joined.episodes.len(), 2);
    assert_eq!(joined.total_frames, 9);
    assert_ne!(joined.fingerprint, fingerprint, "the fingerprint covers the extra data");
    assert_eq!(joined.samples().len(), 4 + 3);
    let s = joined.samples()[4];
    assert_eq!((s.episode, s.t), (1, 2));
    assert_eq!(joined.parts(s, 3, 4).expect("parts").history, vec![4, 5, 6], "frames numbered on after the first dataset");
    assert!(joined.frame_path(6).expect("frame").ends_with("images/train-0000-t002/002.png"));

    let c = tempfile::tempdir().expect("tempdir");
    write_dataset(c.path(), &[record("train-0001-t004", &[1, 0], 4)]);
    let err = Dataset::load(c.path()).expect_err("expert_from past the end").to_string();
    assert!(err.contains("expert_from 4") && err.contains("train-0001-t004"), "{err}");
}

#[test]
fn datagen_records_load_with_frames_and_samples() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path();
    write_dataset(dir, &[record("train-0000", &[1, 2, 8, 0], 0)]);
    let index = std::fs::read_to_string(dir.join("train.json")).expect("index");
    assert!(!index.contains("expert_from"), "absent when 0, so OpenFly readers see their own fields");

    let ds = Dataset::load(dir).expect("dataset");
    assert_eq!(ds.episodes.len(), 1);
    let ep = &ds.episodes[0];
    assert_eq!(ep.id, "train-0000");
    assert_eq!(ep.actions, vec![Primitive::Forward3m, Primitive::TurnLeft30, Primitive::Forward6m, Primitive::Stop]);
    assert_eq!(ep.frames.len(), 4);
    assert!(ep.frames[3].ends_with("images/train-0000/003.png"));
    assert_eq!(ds.samples().len(), 4);
    let last = ds.parts(ds.samples()[3], 3, 4).expect("parts");
    assert_eq!(last.history, vec![1, 2, 3]);
    assert_eq!(last.future, vec![3, 3, 3, 3]);
    assert_eq!(last.actions, vec![Primitive::Stop; 4]);
    // Frames are resized 224 -> 32 with the server's filter.
    let px = worldfly_trainer::data::load_frame(&ep.frames[2], 32, 32).expect("frame");
    assert_eq!(px.len(), 32 * 32 * 3);
    assert_eq!(px[0], 80);
}
