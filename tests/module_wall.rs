//! The module wall, checked on the source text (the crate is one package, so
//! the compiler does not enforce it; ARCHITECTURE.md says why): the domain
//! core imports no async/HTTP/database/command-line crate and none of the edge
//! modules, and its modules form layers, each importing only those below it.
//! Test code (`tests.rs`, `mod tests`, `testing.rs`, `*_tests.rs`) is exempt:
//! tests may build phantoms anywhere.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The core's modules, lowest layer first; a module may import only modules
/// of a lower rank.
const CORE_LAYERS: &[(&str, u32)] = &[
    ("cancel", 0),
    ("imaging", 0),
    ("pointcloud", 0),
    ("segmentation", 1),
    ("landmarks", 1),
    ("registration", 2),
    ("fusion", 3),
    ("metrics", 4),
    ("phantom", 5),
    ("pipeline", 6),
    ("evaluation", 7),
];

/// The edge: the service and the command line; the core imports none of them.
const EDGE: &[&str] = &[
    "service",
    "jobs",
    "store",
    "config",
    "telemetry",
    "cli",
    "auth",
];

/// Crates the core must not use (the service's runtime, web and database
/// stack, the command-line parser).
const FORBIDDEN_CRATES: &[&str] = &[
    "axum",
    "sqlx",
    "tokio",
    "tokio_util",
    "tokio_stream",
    "tower",
    "tower_http",
    "utoipa_axum",
    "reqwest",
    "anyhow",
    "tracing_subscriber",
];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

fn is_test_file(path: &Path) -> bool {
    let name = path.file_name().unwrap().to_str().unwrap();
    name == "tests.rs" || name == "testing.rs" || name.ends_with("_tests.rs")
}

/// The file's code before its `#[cfg(test)] mod tests`, without comment lines.
fn code_of(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap();
    let mut code = String::new();
    let mut lines = text.lines().peekable();
    while let Some(line) = lines.next() {
        let t = line.trim();
        if t == "#[cfg(test)]" {
            if let Some(next) = lines.peek() {
                let n = next.trim();
                if n.starts_with("mod tests") || n.starts_with("pub(crate) mod tests") {
                    break;
                }
            }
        }
        if !t.starts_with("//") {
            code.push_str(line);
            code.push('\n');
        }
    }
    code
}

/// Every `crate::NAME` the code names.
fn crate_paths(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(i) = rest.find("crate::") {
        let tail = &rest[i + "crate::".len()..];
        let name: String = tail
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect();
        // `$crate::` in macros and `super::crate` do not occur; `crate::` is enough
        out.push(name);
        rest = tail;
    }
    out
}

/// Whether `code` uses `krate` as a path root (`krate::…` not preceded by an
/// identifier character or `::`).
fn uses_crate(code: &str, krate: &str) -> bool {
    let needle = format!("{krate}::");
    code.match_indices(&needle).any(|(i, _)| {
        let before = code[..i].chars().next_back();
        !matches!(before, Some(c) if c.is_ascii_alphanumeric() || c == '_' || c == ':')
    })
}

/// The top-level module a file of `src/` belongs to.
fn module_of(src: &Path, path: &Path) -> String {
    let rel = path.strip_prefix(src).unwrap();
    let first = rel
        .components()
        .next()
        .unwrap()
        .as_os_str()
        .to_str()
        .unwrap();
    first.trim_end_matches(".rs").to_string()
}

fn core_files() -> Vec<(String, PathBuf, String)> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let layers: BTreeMap<&str, u32> = CORE_LAYERS.iter().copied().collect();
    files
        .into_iter()
        .filter(|p| !is_test_file(p))
        .map(|p| (module_of(&src, &p), code_of(&p), p))
        .filter(|(m, _, _)| layers.contains_key(m.as_str()))
        .map(|(m, code, p)| (m, p, code))
        .collect()
}

#[test]
fn the_core_imports_no_service_runtime_or_command_line_crate() {
    let mut found = Vec::new();
    for (_, path, code) in core_files() {
        for krate in FORBIDDEN_CRATES {
            if uses_crate(&code, krate) {
                found.push(format!("{} uses {krate}", path.display()));
            }
        }
    }
    assert!(found.is_empty(), "{found:#?}");
}

#[test]
fn the_core_imports_no_edge_module() {
    let mut found = Vec::new();
    for (_, path, code) in core_files() {
        for name in crate_paths(&code) {
            if EDGE.contains(&name.as_str()) {
                found.push(format!("{} imports crate::{name}", path.display()));
            }
        }
    }
    assert!(found.is_empty(), "{found:#?}");
}

/// Also rules out loops between modules: a loop would need an import upwards.
#[test]
fn each_core_module_imports_only_lower_layers() {
    let layers: BTreeMap<&str, u32> = CORE_LAYERS.iter().copied().collect();
    let mut found = Vec::new();
    for (module, path, code) in core_files() {
        let own = layers[module.as_str()];
        for name in crate_paths(&code) {
            if name == module {
                continue;
            }
            if let Some(&rank) = layers.get(name.as_str()) {
                if rank >= own {
                    found.push(format!(
                        "{} ({module}, layer {own}) imports crate::{name} (layer {rank})",
                        path.display()
                    ));
                }
            }
        }
    }
    assert!(found.is_empty(), "{found:#?}");
}

#[test]
fn the_checks_see_imports_where_they_are() {
    // the scanner itself, on text with and without the patterns
    let code = "use crate::phantom::Truth;\nfn f() { tokio::spawn(x); my_tokio::x(); }\n";
    assert_eq!(crate_paths(code), vec!["phantom".to_string()]);
    assert!(uses_crate(code, "tokio"));
    assert!(!uses_crate(
        "fn f() { my_tokio::x(); a::tokio::y(); }",
        "tokio"
    ));
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let modules: Vec<String> = core_files().into_iter().map(|(m, _, _)| m).collect();
    for (name, _) in CORE_LAYERS {
        assert!(
            modules.iter().any(|m| m == name),
            "no file of core module {name} under {}",
            src.display()
        );
    }
}
