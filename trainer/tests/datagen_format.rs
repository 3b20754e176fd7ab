//! The trainer reads exactly what `sim-client datagen` writes: records built
//! from sim-client's own `OpenFlyEpisode` type (so a renamed field fails
//! here), frames at `images/{id}/{k:03}.png`, index `{split}.json`.

use worldfly_sim::datagen::OpenFlyEpisode;
use worldfly_sim::episodes::Split;
use worldfly_proto::action::Primitive;
use worldfly_trainer::data::Dataset;

#[test]
fn datagen_records_load_with_frames_and_samples() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path();
    let actions = vec![1usize, 2, 8, 0];
    let rec = OpenFlyEpisode {
        id: "train-0000".into(),
        image_path: "images/train-0000".into(),
        gpt_instruction: "Turn left at the crossing, then fly 6 m and stop.".into(),
        action: actions.clone(),
        index_list: (0..actions.len()).map(|k| k.to_string()).collect(),
        pos: vec![[0.0, 0.0, 8.0]; actions.len()],
        yaw: vec![0.0; actions.len()],
        map: "canyon-a".into(),
        intersection: 3,
        split: Split::Train,
        goal: [0.0, 9.0, 8.0],
        expert_length: 9.0,
    };
    let folder = dir.join(&rec.image_path);
    std::fs::create_dir_all(&folder).expect("mkdir");
    for k in 0..actions.len() {
        image::RgbImage::from_pixel(224, 224, image::Rgb([k as u8 * 40, 0, 0])).save(folder.join(format!("{k:03}.png"))).expect("png");
    }
    std::fs::write(dir.join("train.json"), serde_json::to_vec(&vec![rec]).expect("json")).expect("write");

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
