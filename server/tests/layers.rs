//! The layers of `server/src` (its lib.rs and server/docs/design.md "Layout"): a module uses only
//! the modules of the layers listed before its own. Read from the source: every `crate::…` path
//! outside comments and test modules must point to an earlier layer or to the module's own.

use std::path::{Path, PathBuf};

/// The layers in order, each a list of module paths (a folder or a file under `server/src`).
const LAYERS: &[&[&str]] = &[
    &["error", "model"],
    &["thesis"],
    &["mission::step", "mission::plan", "mission::lag"],
    &["api"],
    &["preflight"],
    &["recording"],
    &["mission::lockstep", "mission::refusal", "mission::archive"],
    &["process"],
    &["http"],
];

/// The layer of a module path (`mission::lag::FixedLag` → 2), by its longest listed prefix.
fn layer_of(path: &str) -> Option<usize> {
    LAYERS
        .iter()
        .enumerate()
        .flat_map(|(i, mods)| mods.iter().map(move |m| (i, *m)))
        .filter(|(_, m)| path == *m || path.starts_with(&format!("{m}::")))
        .max_by_key(|(_, m)| m.len())
        .map(|(i, _)| i)
}

/// The module path of a source file: `src/mission/lag.rs` → `mission::lag`, `src/api/mod.rs` → `api`.
fn module_of(src: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(src).expect("under src");
    let mut parts: Vec<String> = rel
        .with_extension("")
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if parts.last().is_some_and(|p| p == "mod") {
        parts.pop();
    }
    parts.join("::")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("readable folder") {
        let path = entry.expect("entry").path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// Every `crate::a::b` path in the code of `text` (comments and what follows the first
/// `#[cfg(test)]` left out), with its line number. A grouped import
/// `crate::mission::{lag::FixedLag, step}` gives one path per item.
fn crate_paths(text: &str) -> Vec<(usize, String)> {
    let code: String = text
        .lines()
        .take_while(|l| !l.trim_start().starts_with("#[cfg(test)]"))
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n");
    let mut found = Vec::new();
    let mut from = 0;
    while let Some(i) = code[from..].find("crate::") {
        let start = from + i;
        let line = code[..start].matches('\n').count() + 1;
        let (paths, end) = paths_at(&code, start + "crate::".len());
        found.extend(paths.into_iter().map(|p| (line, p)));
        from = end;
    }
    found
}

/// The paths of the use tree at `at` (after `crate::`), and where it ends.
fn paths_at(code: &str, at: usize) -> (Vec<String>, usize) {
    let is_path = |c: char| c.is_alphanumeric() || c == '_' || c == ':';
    let len = code[at..]
        .find(|c: char| !is_path(c))
        .unwrap_or(code.len() - at);
    let prefix = &code[at..at + len];
    let after = at + len;
    if !(prefix.ends_with("::") && code[after..].starts_with('{')) {
        return (vec![prefix.trim_end_matches(':').to_string()], after);
    }
    // A group: split its items at the top-level commas and expand each.
    let mut depth = 0;
    let mut close = after;
    for (k, c) in code[after..].char_indices() {
        match c {
            '{' => depth += 1,
            '}' => {
                depth -= 1;
                if depth == 0 {
                    close = after + k;
                    break;
                }
            }
            _ => {}
        }
    }
    let inner = &code[after + 1..close];
    let (mut items, mut level, mut begin) = (Vec::new(), 0, 0);
    for (k, c) in inner.char_indices() {
        match c {
            '{' => level += 1,
            '}' => level -= 1,
            ',' if level == 0 => {
                items.push(&inner[begin..k]);
                begin = k + 1;
            }
            _ => {}
        }
    }
    items.push(&inner[begin..]);
    let mut paths = Vec::new();
    for item in items.iter().map(|i| i.trim()).filter(|i| !i.is_empty()) {
        let text = format!("{prefix}{}", item.split(" as ").next().unwrap_or(item));
        let (sub, _) = paths_at(&text, 0);
        paths.extend(
            sub.into_iter()
                .map(|p| p.trim_end_matches("::self").to_string()),
        );
    }
    (paths, close + 1)
}

/// The uses of a later layer in the files of `src`, as `file:line uses path`.
fn upward_uses(src: &Path) -> Vec<String> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    files.sort();
    let mut wrong = Vec::new();
    for file in files {
        let module = module_of(src, &file);
        // lib.rs and the binary sit above every layer.
        let Some(own) = layer_of(&module) else {
            continue;
        };
        let text = std::fs::read_to_string(&file).expect("readable source");
        for (line, path) in crate_paths(&text) {
            match layer_of(&path) {
                Some(used) if used > own => wrong.push(format!(
                    "{}:{line} ({module}, layer {own}) uses crate::{path} (layer {used})",
                    file.display()
                )),
                Some(_) => {}
                None => wrong.push(format!(
                    "{}:{line} uses crate::{path}, which no layer lists",
                    file.display()
                )),
            }
        }
    }
    wrong
}

#[test]
fn every_module_uses_only_earlier_layers() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let wrong = upward_uses(&src);
    assert!(
        wrong.is_empty(),
        "uses against the layers:\n{}",
        wrong.join("\n")
    );
}

#[test]
fn an_upward_use_is_found() {
    let dir = std::env::temp_dir().join(format!("clarity-layers-{}", std::process::id()));
    let model = dir.join("model");
    std::fs::create_dir_all(&model).unwrap();
    std::fs::write(
        model.join("grid.rs"),
        "//! crate::http in a comment is fine\nuse crate::mission::{lag, step};\nuse crate::error::ModelError;\n\
         #[cfg(test)]\nmod tests { use crate::http::App; }\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("api.rs"),
        "use crate::mission::lockstep::Change;\n",
    )
    .unwrap();
    let wrong = upward_uses(&dir);
    std::fs::remove_dir_all(&dir).unwrap();
    // grid.rs's group gives two uses, mission::lag and mission::step, both of later layers.
    assert_eq!(wrong.len(), 3, "{wrong:#?}");
    assert!(wrong[0].contains("api.rs:1") && wrong[0].contains("crate::mission::lockstep::Change"));
    assert!(wrong[1].contains("grid.rs:2") && wrong[1].contains("crate::mission::lag"));
}
