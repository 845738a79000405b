//! The detector's COCO mAP against pycocotools on hand-made sets (fixture written by
//! `fixtures/gen_coco_fixture.py`; no Python needed here).

use follower::detector::metrics::{coco_map, from_coco, CocoDet, CocoGt};
use serde::Deserialize;

#[derive(Deserialize)]
struct Set {
    name: String,
    gt: CocoGt,
    dets: Vec<CocoDet>,
    stats0: f64,
    stats1: f64,
}

#[derive(Deserialize)]
struct Fixture {
    sets: Vec<Set>,
}

#[test]
fn map_matches_pycocotools() {
    let text = include_str!("fixtures/coco_map.json");
    let fixture: Fixture = serde_json::from_str(text).expect("fixture parses");
    assert!(fixture.sets.len() >= 8);
    let mut worst = 0f64;
    for s in &fixture.sets {
        let images = from_coco(&s.gt, &s.dets);
        let stats = coco_map(&images);
        let d0 = (stats.map50_95 - s.stats0).abs();
        let d1 = (stats.map50 - s.stats1).abs();
        assert!(
            d0 <= 1e-6 && d1 <= 1e-6,
            "{}: ours {:.9} / {:.9}, pycocotools {:.9} / {:.9}",
            s.name,
            stats.map50_95,
            stats.map50,
            s.stats0,
            s.stats1
        );
        worst = worst.max(d0).max(d1);
    }
    println!("largest deviation from pycocotools: {worst:.3e}");
}
