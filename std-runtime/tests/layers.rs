//! The runtime's modules form layers: each imports only from layers below it
//! (`crate::` paths in code; comments are not imports). See `src/lib.rs`.

use std::path::Path;

/// Top-level modules by layer, lowest first; a module may use only modules
/// of a lower layer.
const LAYERS: &[&[&str]] = &[
    &["error", "rng"],
    &["io"],
    &["dataset", "mesh"],
    &["config", "synth"],
    &["eval"],
    &["report"],
    &["engine"],
    &["app"],
];

fn layer(module: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&module))
}

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn modules_import_only_from_lower_layers() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut wrong = Vec::new();
    let mut seen = 0;
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let top = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let module = top.trim_end_matches(".rs");
        if module == "lib" || module == "main" {
            continue;
        }
        let own = layer(module).unwrap_or_else(|| {
            panic!(
                "{}: module `{module}` is in no layer of LAYERS",
                rel.display()
            )
        });
        let text = std::fs::read_to_string(f).unwrap();
        for (n, line) in text.lines().enumerate() {
            let code = line.trim_start();
            if code.starts_with("//") {
                continue;
            }
            for (i, _) in code.match_indices("crate::") {
                let name: String = code[i + 7..]
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                    .collect();
                seen += 1;
                // The crate root re-exports `error::{Error, Result}`.
                let name = match name.as_str() {
                    "Error" | "Result" => "error".to_string(),
                    _ => name,
                };
                if name == module {
                    continue;
                }
                match layer(&name) {
                    Some(l) if l < own => {}
                    _ => wrong.push(format!(
                        "{}:{}: `{module}` uses `crate::{name}`",
                        rel.display(),
                        n + 1
                    )),
                }
            }
        }
    }
    assert!(
        seen > 50,
        "only {seen} `crate::` paths found: is the source tree where expected?"
    );
    assert!(
        wrong.is_empty(),
        "imports going up or sideways:\n{}",
        wrong.join("\n")
    );
}
