//! Memory budgets: the `mcu` family's whole SLAM arenas fit in 256 KiB, 512 KiB
//! and 1 MiB with the C ABI's handle, and a
//! system runs in exactly the arena size `Budget` reports (and is refused with
//! an arena error one 64-byte block less); a tracking-only localizer of the same
//! configuration tracks a saved map in its smaller budget.

use qqslam::config::slam::slam_config;
use qqslam::config::Config;
use qqslam::dataset::{open, Dataset, LoadOptions};
use qqslam_core::arena::ARENA_ALIGN;
use qqslam_core::error::ArenaError;
use qqslam_core::scene::SceneError;
use qqslam_core::slam::{SerialEvaluator, SlamConfig, SlamSystem};
use qqslam_core::{Arena, Budget};
use std::path::Path;

fn mcu() -> SlamConfig {
    let c = Config::preset("mcu").unwrap();
    slam_config(&c, c.bound.configured()).unwrap()
}

fn fixture() -> Box<dyn Dataset> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/synthetic-tum");
    open(&p, LoadOptions::default()).unwrap()
}

/// Creates the system and its evaluator in `buf` and tracks `frames` frames;
/// returns the largest translational error against ground truth (metres).
fn run_in(buf: &mut [u8], cfg: SlamConfig, frames: usize) -> Result<f32, SceneError> {
    let data = fixture();
    let k = data.intrinsics();
    let mut arena = Arena::new(buf);
    let mut slam = SlamSystem::new(cfg, &mut arena)?;
    let mut eval = SerialEvaluator::new(&cfg.scene, &mut arena)?;
    let mut worst = 0.0f32;
    for i in 0..frames {
        let f = data.frame(i).unwrap();
        let gt = f.gt_pose.unwrap();
        let first = (i == 0).then_some(gt);
        let r = slam.process_frame(&f.view().unwrap(), &k, first, &mut eval)?;
        worst = worst.max((r.pose.translation - gt.translation).length());
    }
    Ok(worst)
}

/// The C ABI's handle and headroom for it, on top of the SLAM arena: the
/// handle is 3.3 KiB (measured by `tests/c/mcu_static.c`).
const HANDLE_ALLOWANCE: usize = 8 * 1024;

#[test]
fn mcu_family_fits_its_parts_with_the_c_handle() {
    for (preset, kib) in [("mcu-256k", 256), ("mcu", 512), ("mcu-1m", 1024)] {
        let c = Config::preset(preset).unwrap();
        let b = Budget::for_config(&slam_config(&c, c.bound.configured()).unwrap()).unwrap();
        eprintln!(
            "{preset} budget: {} bytes ({:.1} KiB) of {kib} KiB",
            b.total(),
            b.total() as f64 / 1024.0
        );
        assert!(
            b.total() + HANDLE_ALLOWANCE <= kib * 1024,
            "{preset}: {b:?}"
        );
    }
}

#[test]
fn mcu_system_runs_in_exactly_its_budget() {
    let cfg = mcu();
    let total = Budget::for_config(&cfg).unwrap().total();
    assert_eq!(total, Budget::plan(&cfg).unwrap().bytes());
    // Offset 1: the buffer's start is misaligned, so the start padding is used.
    let mut storage = vec![0u8; total + 1];
    let worst = run_in(&mut storage[1..], cfg, 6).unwrap();
    eprintln!(
        "mcu preset, 6 fixture frames: max translation error {:.2} cm",
        worst * 100.0
    );
    assert!(worst.is_finite());
    let mut short = vec![0u8; total - ARENA_ALIGN];
    match run_in(&mut short, cfg, 1) {
        Err(SceneError::Arena(ArenaError::TooSmall { .. })) => {}
        other => panic!("one block less must be an arena error, got {other:?}"),
    }
}

fn budget_cli(args: &[&str]) -> (bool, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_qqslam"))
        .arg("budget")
        .args(args)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

/// The `total` row's byte count.
fn printed_total(text: &str) -> usize {
    let line = text.lines().find(|l| l.starts_with("total")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

#[test]
fn budget_command_prints_the_core_figures_for_presets_and_files() {
    let (ok, text) = budget_cli(&["--preset", "mcu"]);
    assert!(ok, "{text}");
    let total = Budget::for_config(&mcu()).unwrap().total();
    assert_eq!(printed_total(&text), total);
    // A file on the command line, with its own preset and an override of it.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("c.toml");
    std::fs::write(&file, "preset = \"mcu\"\n[tracking]\nrays = 1000\n").unwrap();
    let (ok, text) = budget_cli(&[file.to_str().unwrap()]);
    assert!(ok, "{text}");
    assert!(printed_total(&text) > total);
    let (ok, text) = budget_cli(&["--preset", "nope"]);
    assert!(!ok && text.contains("unknown preset"), "{text}");
    let (ok, text) = budget_cli(&["--all-presets"]);
    assert!(
        ok && text.lines().count() == 2 + Budget::PARTS + 3,
        "{text}"
    );
}

/// Tracking only (`Localizer`): a map of the `mcu` configuration built by the
/// whole system over the fixture (keyframes at their ground-truth poses, as a
/// desktop survey would), saved, and loaded by a localizer that runs in exactly
/// `Budget::tracking_only` bytes (plus the start padding) and tracks the frames
/// in reverse order from the last one's pose.
#[test]
fn mcu_localizer_tracks_a_saved_map_in_its_tracking_only_budget() {
    use qqslam_core::persist;
    use qqslam_core::slam::Localizer;
    let cfg = mcu();
    let data = fixture();
    let k = data.intrinsics();
    let budget = Budget::for_config(&cfg).unwrap();
    let mut storage = vec![0u8; budget.total()];
    let mut arena = Arena::new(&mut storage);
    let mut slam = SlamSystem::new(cfg, &mut arena).unwrap();
    let mut eval = SerialEvaluator::new(&cfg.scene, &mut arena).unwrap();
    for i in 0..data.len() {
        let f = data.frame(i).unwrap();
        slam.process_frame_known_keyframes(&f.view().unwrap(), &k, f.gt_pose.unwrap(), &mut eval)
            .unwrap();
    }
    let mut map = vec![0u8; persist::serialized_len(slam.model(), None)];
    persist::serialize(slam.model(), None, &mut map).unwrap();

    let need = Localizer::plan(&cfg).unwrap().bytes();
    assert_eq!(need, budget.tracking_only() + budget.padding);
    eprintln!(
        "mcu localizer: {} bytes ({:.1} KiB) against {:.1} KiB for the whole system",
        need,
        need as f64 / 1024.0,
        budget.total() as f64 / 1024.0
    );
    let mut short = vec![0u8; need - ARENA_ALIGN];
    assert!(matches!(
        Localizer::new(cfg, &mut Arena::new(&mut short)),
        Err(SceneError::Arena(ArenaError::TooSmall { .. }))
    ));
    let mut buf = vec![0u8; need + 1];
    let mut arena = Arena::new(&mut buf[1..]);
    let mut loc = Localizer::new(cfg, &mut arena).unwrap();
    let last = data.frame(data.len() - 1).unwrap();
    assert!(
        loc.track(&last.view().unwrap(), &k).is_err(),
        "tracking before a start pose"
    );
    // A corrupted map is refused and the loaded one kept (tracking below uses it).
    loc.load_map(&map).unwrap();
    let mut other = map.clone();
    other[20] ^= 1;
    assert!(loc.load_map(&other).is_err());
    loc.start(last.gt_pose.unwrap()).unwrap();
    let mut sq = 0.0f64;
    let mut worst = 0.0f32;
    for i in (0..data.len() - 1).rev() {
        let f = data.frame(i).unwrap();
        let t = loc.track(&f.view().unwrap(), &k).unwrap();
        let e = (t.pose.translation - f.gt_pose.unwrap().translation).length();
        sq += f64::from(e * e);
        worst = worst.max(e);
    }
    let rmse = (sq / (data.len() - 1) as f64).sqrt();
    eprintln!(
        "mcu localizer, {} fixture frames in reverse: translational RMSE {:.2} cm, worst {:.2} cm",
        data.len() - 1,
        rmse * 100.0,
        worst * 100.0
    );
    assert!(rmse < 0.03, "RMSE {rmse} m");
}
