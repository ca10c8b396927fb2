//! The C ABI end to end: builds `capi/` (release, its own target directory),
//! converts the synthetic TUM fixture into raw frames with this crate's loaders,
//! compiles `tests/c/slam_smoke.c` with the system C compiler against the static
//! library and `capi/include/qqslam.h`, runs it (error paths, SLAM over 20
//! frames with a translational RMSE bound, SDF queries) and runs it again under
//! valgrind (skipped, with a message, when valgrind is not installed, unless
//! `QQSLAM_REQUIRE_VALGRIND` is set, as `.ci/run` does).

use qqslam::config::Config;
use qqslam::dataset::{open, LoadOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

/// TUM depth PNGs store metres * 5000, so the round trip through u16 is exact.
const DEPTH_SCALE: f32 = 5000.0;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn run(cmd: &mut Command, what: &str) -> String {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("{what}: cannot start {cmd:?}: {e}"));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    eprintln!("--- {what}\n{stdout}");
    stdout
}

/// Builds the static library; returns its path.
fn build_capi() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map_or_else(|| root().join("target"), PathBuf::from)
        .join("capi");
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    run(
        Command::new(cargo)
            .args(["build", "--release", "--quiet", "--manifest-path"])
            .arg(root().join("capi/Cargo.toml"))
            .arg("--target-dir")
            .arg(&target),
        "cargo build capi",
    );
    target.join("release/libqqslam_capi.a")
}

/// Writes `meta.txt` and `frames.raw` (see slam_smoke.c's header comment) of
/// the synthetic TUM fixture.
fn convert_fixture(dir: &Path) {
    convert(&root().join("fixtures/synthetic-tum"), dir);
}

/// Writes `meta.txt` and `frames.raw` of the synthetic-room sequence in `data`
/// (the `synthetic` preset's bound) into `dir`.
fn convert(data: &Path, dir: &Path) {
    let data = open(data, LoadOptions::default()).unwrap();
    let k = data.intrinsics();
    let bound = Config::preset("synthetic").unwrap().bound;
    let mut meta = format!(
        "{} {} {} {} {} {} {} {}\n{} {} {} {} {} {}\n",
        k.width,
        k.height,
        k.fx,
        k.fy,
        k.cx,
        k.cy,
        DEPTH_SCALE,
        data.len(),
        bound.min[0],
        bound.min[1],
        bound.min[2],
        bound.max[0],
        bound.max[1],
        bound.max[2]
    );
    let mut raw = std::fs::File::create(dir.join("frames.raw")).unwrap();
    for i in 0..data.len() {
        let f = data.frame(i).unwrap();
        let p = f.gt_pose.expect("the fixture has ground truth");
        let (q, t) = (p.quat(), p.translation);
        meta += &format!("{} {} {} {} {} {} {}\n", t.x, t.y, t.z, q.x, q.y, q.z, q.w);
        raw.write_all(&f.rgb).unwrap();
        for d in &f.depth {
            let v = (d * DEPTH_SCALE).round().clamp(0.0, 65535.0) as u16;
            raw.write_all(&v.to_le_bytes()).unwrap();
        }
    }
    std::fs::write(dir.join("meta.txt"), meta).unwrap();
}

/// Compiles `tests/c/NAME.c` against the static library into `dir`; returns the program.
fn compile_c(name: &str, lib: &Path, dir: &Path) -> PathBuf {
    let exe = dir.join(name);
    let cc = std::env::var_os("CC").unwrap_or_else(|| "cc".into());
    run(
        Command::new(cc)
            .args(["-std=c99", "-O2", "-g", "-Wall", "-Wextra", "-Werror", "-I"])
            .arg(root().join("capi/include"))
            .arg(root().join(format!("tests/c/{name}.c")))
            .arg(lib)
            .args(["-lm", "-o"])
            .arg(&exe),
        &format!("cc {name}.c"),
    );
    exe
}

fn valgrind_available() -> bool {
    Command::new("valgrind")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
}

#[test]
fn c_program_runs_slam_through_the_abi() {
    let lib = build_capi();
    let dir = tempfile::tempdir().unwrap();
    convert_fixture(dir.path());
    let exe = compile_c("slam_smoke", &lib, dir.path());
    // 20 frames, 60 initial mapping iterations. Bound 3 cm: the Rust pipeline's
    // test (slam_loop.rs) holds ATE < 3 cm with the same model sizes; here the
    // first pose is ground truth, so the plain RMSE needs no alignment.
    let out = run(
        Command::new(&exe)
            .arg(dir.path())
            .args(["20", "60", "0.03"]),
        "slam_smoke",
    );
    assert!(out.contains("all C ABI checks passed"));

    if !valgrind_available() {
        assert!(
            std::env::var_os("QQSLAM_REQUIRE_VALGRIND").is_none(),
            "QQSLAM_REQUIRE_VALGRIND is set but valgrind cannot be run"
        );
        eprintln!("SKIPPED: valgrind is not installed; the C ABI was not checked under valgrind");
        return;
    }
    // Under valgrind (~50x slower): 3 frames of the program's `quick` sizes with
    // 5 initial iterations still run every path (map initialisation, tracking,
    // a keyframe with bundle adjustment and re-fusion, queries, error paths);
    // the RMSE bound is only a sanity check there.
    let out = run(
        Command::new("valgrind")
            .args([
                "--error-exitcode=1",
                "--leak-check=full",
                "--errors-for-leak-kinds=all",
                "-q",
            ])
            .arg(&exe)
            .arg(dir.path())
            .args(["3", "5", "0.10", "quick"]),
        "valgrind slam_smoke",
    );
    assert!(out.contains("all C ABI checks passed"));
}

/// The `mcu` configuration as firmware runs it (tests/c/mcu_static.c): the
/// handle and the system in one static 512 KiB arena, no malloc, on 150 frames
/// of a 160x120 synthetic room with Kinect-like depth noise, tracked within
/// 2.5 cm translational RMSE (the first pose given, no alignment; 1.54 cm
/// measured); then a tracking-only handle in a second static arena loads the
/// saved map and tracks the frames in reverse within 4.5 cm of ground truth
/// (3.04 cm measured).
#[test]
fn c_program_tracks_the_mcu_configuration_from_a_static_arena() {
    let lib = build_capi();
    let dir = tempfile::tempdir().unwrap();
    let room = dir.path().join("room");
    let params = qqslam::synth::SynthParams {
        frames: 150,
        width: 160,
        height: 120,
        noise: true,
        write_gt: false,
        ..Default::default()
    };
    qqslam::synth::generate(
        &room,
        qqslam::synth::Layout::Tum,
        &params,
        qqslam::io::Overwrite(false),
        |_, _| {},
    )
    .unwrap();
    convert(&room, dir.path());
    let exe = compile_c("mcu_static", &lib, dir.path());
    let out = run(
        Command::new(&exe)
            .arg(dir.path())
            .args(["150", "0.025", "0.045"]),
        "mcu_static",
    );
    assert!(out.contains("mcu static-arena checks passed"));
}

/// The panic handler of the library must stop the process, not spin. No input
/// reaches it through the API, so a C program calls it directly: the handler's
/// symbol (mangled, found with `nm`) is aliased to a C name at link time, and
/// the handler ignores its argument. The program must die by a signal well
/// within the time limit.
#[cfg(target_os = "linux")]
#[test]
fn the_panic_handler_stops_the_program_instead_of_hanging() {
    use std::os::unix::process::ExitStatusExt;
    use std::time::{Duration, Instant};
    let lib = build_capi();
    let symbols = run(Command::new("nm").arg(&lib), "nm libqqslam_capi.a");
    let handler = symbols
        .lines()
        .filter_map(|l| {
            l.split_whitespace()
                .collect::<Vec<_>>()
                .get(1..3)
                .map(|v| (v[0], v[1]))
        })
        .find(|&(kind, name)| kind == "T" && name.ends_with("rust_begin_unwind"))
        .map(|(_, name)| name.to_string())
        .expect("the panic handler's symbol in the library");
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("panic.c");
    std::fs::write(
        &src,
        "void qqslam_test_panic(const void *info);\n\
         int main(void) { qqslam_test_panic(0); return 0; }\n",
    )
    .unwrap();
    let exe = dir.path().join("panic");
    let cc = std::env::var_os("CC").unwrap_or_else(|| "cc".into());
    run(
        Command::new(cc)
            .arg(&src)
            .arg(&lib)
            // `-u` pulls the handler's archive member into the link.
            .arg(format!(
                "-Wl,-u,{handler},--defsym=qqslam_test_panic={handler}"
            ))
            .args(["-lm", "-o"])
            .arg(&exe),
        "cc panic.c",
    );
    let mut child = Command::new(&exe).spawn().unwrap();
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if start.elapsed() > Duration::from_secs(10) {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let status = status.expect("the panic handler hangs instead of stopping the program");
    assert!(
        status.signal().is_some(),
        "the panic handler returned normally: {status}"
    );
}
