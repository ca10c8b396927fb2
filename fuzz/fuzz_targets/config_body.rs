//! The configuration as `qqslam run --config FILE --set KEY=VALUE ...`
//! resolves it: the input is a TOML file, then a line `--set`, then one
//! override per line (no such line: no overrides). An accepted configuration
//! goes on into the core configuration of a run and its memory budget, and
//! must print as TOML.

use qqslam::config::Config;
use std::path::Path;

pub fn run(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let (file, overrides) = match text.split_once("\n--set\n") {
        Some((file, sets)) => (file, sets.lines().map(str::to_string).collect()),
        None => (text.as_ref(), Vec::new()),
    };
    let path = Path::new("fuzz.toml");
    for source in [Some((path, file)), None] {
        let Ok(cfg) = Config::resolve_text(None, source, &overrides) else {
            continue;
        };
        assert!(cfg.check().is_ok(), "a resolved configuration passes check");
        let _ = cfg.to_toml();
        let bound = qqslam_core::encoding::SceneBound::new(cfg.bound.min, cfg.bound.max);
        if let Ok(slam) = qqslam::config::slam::slam_config(&cfg, bound) {
            let _ = qqslam_core::Budget::for_config(&slam);
        }
    }
}
