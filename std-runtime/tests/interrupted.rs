//! Interrupted and failed commands: SIGINT / SIGTERM stop the `qqslam` binary
//! cleanly, and whatever moment the signal lands, the output folder holds
//! either the complete new outputs or exactly what it held before; no
//! temporary file or staging folder survives.
#![cfg(unix)]

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Every entry under `dir` (hidden ones included) with its contents; folders as `NAME/`.
fn snapshot(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries {
            let p = e.unwrap().path();
            let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
            if p.is_dir() {
                out.insert(format!("{rel}/"), Vec::new());
                walk(root, &p, out);
            } else {
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut m = BTreeMap::new();
    walk(dir, dir, &mut m);
    m
}

fn hidden_entries(dir: &Path) -> Vec<String> {
    snapshot(dir)
        .into_keys()
        .filter(|k| k.split('/').any(|c| c.starts_with('.')))
        .collect()
}

fn spawn(args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_qqslam"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run qqslam")
}

fn signal(child: &Child, sig: i32) {
    let pid = i32::try_from(child.id()).unwrap();
    // SAFETY: `kill` has no memory-safety preconditions; the pid is our child's.
    let r = unsafe { libc::kill(pid, sig) };
    assert_eq!(r, 0, "kill({pid}, {sig})");
}

/// Waits for `child` (killing it after `limit`: a hang fails the test); exit
/// code and stderr.
fn finish(mut child: Child, limit: Duration) -> (Option<i32>, String) {
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!(
                "qqslam still running after {limit:?}\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A run of 8 fixture frames into `out`, interrupted `delay` after its start
/// by `signals` (200 ms apart); returns the exit code and stderr.
fn interrupted_run(out: &Path, delay: Duration, signals: &[i32]) -> (Option<i32>, String) {
    run_with(out, delay, signals, &[])
}

fn run_with(out: &Path, delay: Duration, signals: &[i32], extra: &[&str]) -> (Option<i32>, String) {
    let fixture = common::fixture("synthetic-tum");
    let mut args = vec![
        "run",
        "-q",
        s(&fixture),
        "-o",
        s(out),
        "--max-frames",
        "8",
        "--force",
    ];
    args.extend_from_slice(extra);
    let child = spawn(&args);
    std::thread::sleep(delay);
    for &sig in signals {
        signal(&child, sig);
        std::thread::sleep(Duration::from_millis(200));
    }
    finish(child, Duration::from_secs(300))
}

#[test]
fn an_interrupted_run_leaves_a_new_output_folder_uncreated() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let (code, err) = interrupted_run(&out, Duration::from_millis(1500), &[libc::SIGINT]);
    assert_eq!(code, Some(130), "{err}");
    assert!(
        err.contains("interrupted at frame") && err.contains("was not created"),
        "{err}"
    );
    assert!(!out.exists(), "{:?}", snapshot(&out).keys());
}

#[test]
fn an_interrupted_ray_parallel_run_stops_while_frames_are_still_being_decoded() {
    // The loader runs ahead of the loop with a 3-frame channel: stopped early
    // in 20 frames, it is blocked on a full channel until the loop lets go of it.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let fixture = common::fixture("synthetic-tum");
    let child = spawn(&[
        "run",
        "-q",
        s(&fixture),
        "-o",
        s(&out),
        "--schedule",
        "ray-parallel",
    ]);
    std::thread::sleep(Duration::from_millis(1500));
    signal(&child, libc::SIGINT);
    let (code, err) = finish(child, Duration::from_secs(120));
    assert_eq!(code, Some(130), "{err}");
    assert!(err.contains("interrupted at frame"), "{err}");
    assert!(!out.exists(), "{:?}", snapshot(&out).keys());
}

#[test]
fn an_interrupted_forced_run_keeps_the_earlier_outputs_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    std::fs::create_dir(&out).unwrap();
    for (name, text) in [
        ("trajectory.txt", "earlier run"),
        ("map.qqm", "earlier map"),
        ("notes.txt", "mine"),
    ] {
        std::fs::write(out.join(name), text).unwrap();
    }
    let before = snapshot(&out);
    // One signal: stop at the next frame. Two: stop at once (the staging
    // folder is removed by the signal handler, not by unwinding).
    for signals in [&[libc::SIGTERM][..], &[libc::SIGINT, libc::SIGINT]] {
        let (code, err) = interrupted_run(&out, Duration::from_millis(2000), signals);
        assert_eq!(code, Some(130), "{signals:?}: {err}");
        assert!(err.contains("interrupted"), "{err}");
        assert_eq!(
            snapshot(&out),
            before,
            "{signals:?}: the output folder changed"
        );
    }
}

#[test]
fn a_completed_run_leaves_no_staging_folder_or_temporary_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let quick = [
        "--set",
        "mapping.first_iterations=5",
        "--set",
        "tracking.iterations=2",
    ];
    let (code, err) = run_with(&out, Duration::ZERO, &[], &quick);
    assert_eq!(code, Some(0), "{err}");
    assert!(out.join("metrics.json").is_file());
    assert!(out.join("map.qqm").is_file());
    assert_eq!(hidden_entries(&out), Vec::<String>::new());
}

#[test]
fn an_interrupted_synth_leaves_no_partial_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seq");
    let child = spawn(&[
        "synth",
        "-q",
        "--out",
        s(&out),
        "--frames",
        "3000",
        "--width",
        "160",
        "--height",
        "120",
    ]);
    std::thread::sleep(Duration::from_millis(1500));
    signal(&child, libc::SIGINT);
    let (code, err) = finish(child, Duration::from_secs(60));
    assert_eq!(code, Some(130), "{err}");
    assert!(!out.exists(), "{:?}", snapshot(&out).keys());
}

#[test]
fn a_staging_folder_of_a_killed_run_is_removed_by_the_next_run() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let child = spawn(&[
        "run",
        "-q",
        s(&common::fixture("synthetic-tum")),
        "-o",
        s(&out),
        "--max-frames",
        "8",
    ]);
    std::thread::sleep(Duration::from_millis(1500));
    signal(&child, libc::SIGKILL);
    let (code, _) = finish(child, Duration::from_secs(60));
    assert_eq!(code, None, "killed by the signal");
    assert!(
        !hidden_entries(&out).is_empty(),
        "SIGKILL cannot be handled: the staging folder should still be there"
    );
    let (code, err) = interrupted_run(&out, Duration::from_millis(1500), &[libc::SIGINT]);
    assert_eq!(code, Some(130), "{err}");
    assert!(
        err.contains("unfinished output of a run that was killed"),
        "{err}"
    );
    assert_eq!(hidden_entries(&out), Vec::<String>::new());
}
