//! Every citation of the mathematics and the design notes resolves inside the repository.
//!
//! Code and docs cite server/docs/math.md by section (`math.md §3`, ranges `math.md §5-§6`, lists
//! `math.md §1, §2 and §4`) and server/docs/design.md by heading (`design.md "Storage"`). This test
//! reads every source, script and doc file of the workspace (.rs, .md, .js, .css, .html, .py, .sh,
//! .toml; not target/, node_modules/ or .git/) and checks that each cited section has its heading,
//! `## §N.` in math.md and `## Name` in design.md, and that nothing cites the documents that used
//! to live outside the repository.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};

/// Citations of documents outside the repository. (This file names them, so it is not searched
/// for them.)
const FORBIDDEN: [&str; 5] = [
    "MATH §",
    "DESIGN \"",
    "MATH.md",
    "DESIGN.md",
    "/work/shared",
];

const THIS_FILE: &str = "server/tests/math_citations.rs";

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the server crate lives in the workspace")
        .to_path_buf()
}

/// Every .rs, .md and .js file under `dir`, as (path relative to `root` with '/', contents).
fn sources(root: &Path, dir: &Path, out: &mut Vec<(String, String)>) {
    let mut entries: Vec<_> = fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("a directory entry").path())
        .collect();
    entries.sort();
    for path in entries {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if path.is_dir() {
            if !matches!(name, "target" | "node_modules" | ".git") {
                sources(root, &path, out);
            }
        } else if [".rs", ".md", ".js", ".css", ".html", ".py", ".sh", ".toml"]
            .iter()
            .any(|ext| name.ends_with(ext))
        {
            let rel = path
                .strip_prefix(root)
                .expect("under the root")
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect::<Vec<_>>()
                .join("/");
            // Not UTF-8 is not a source file of ours.
            if let Ok(text) = fs::read_to_string(&path) {
                out.push((rel, text));
            }
        }
    }
}

/// The sections `## §N. Title` of math.md, in order.
fn math_sections(math_md: &str) -> Vec<u32> {
    math_md
        .lines()
        .filter_map(|l| l.strip_prefix("## §"))
        .filter_map(|rest| {
            let (n, title) = rest.split_once(". ")?;
            (!title.trim().is_empty()).then(|| n.parse().ok())?
        })
        .collect()
}

/// The headings `## Name` of design.md.
fn design_sections(design_md: &str) -> BTreeSet<String> {
    design_md
        .lines()
        .filter_map(|l| l.strip_prefix("## "))
        .map(|h| h.trim().to_string())
        .collect()
}

/// The digits at the start of `s`, as a number, and the rest.
fn number(s: &str) -> Option<(u32, &str)> {
    let end = s.find(|c: char| !c.is_ascii_digit()).unwrap_or(s.len());
    Some((s[..end].parse().ok()?, &s[end..]))
}

/// The sections one citation names, parsed from just after "math.md ": `§3`, `§3-§4`, `§3-4`,
/// `§1, §2 and §4`. None if no section number follows.
fn cited_sections(after: &str) -> Option<Vec<u32>> {
    let (first, mut rest) = number(after.strip_prefix('§')?)?;
    let mut out = vec![first];
    loop {
        if let Some(r) = rest.strip_prefix('-').or_else(|| rest.strip_prefix('–')) {
            let r = r.strip_prefix('§').unwrap_or(r);
            if let Some((last, r)) = number(r) {
                let from = *out.last().expect("one at least");
                out.extend(from + 1..=last);
                rest = r;
                continue;
            }
        }
        if let Some(r) = [", §", " and §", ", and §"]
            .iter()
            .find_map(|sep| rest.strip_prefix(sep))
            && let Some((n, r)) = number(r)
        {
            out.push(n);
            rest = r;
            continue;
        }
        return Some(out);
    }
}

/// The names one design.md citation gives, parsed from just after `design.md `:
/// `"Storage"` or `"Data flow", "Time"`.
fn cited_names(after: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = after;
    while let Some(r) = rest.strip_prefix('"') {
        let Some((name, r)) = r.split_once('"') else {
            break;
        };
        out.push(name.to_string());
        match r.strip_prefix(", ") {
            Some(r) if r.starts_with('"') => rest = r,
            _ => break,
        }
    }
    out
}

/// Everything wrong with `files` against the two documents, one message per problem, and the
/// number of citations checked.
fn problems(files: &[(String, String)], math_md: &str, design_md: &str) -> (Vec<String>, usize) {
    let sections: BTreeSet<u32> = math_sections(math_md).into_iter().collect();
    let headings = design_sections(design_md);
    let mut out = Vec::new();
    let mut checked = 0;
    for (path, text) in files {
        for (i, line) in text.lines().enumerate() {
            let at = format!("{path}:{}", i + 1);
            for (pos, _) in line.match_indices("math.md ") {
                let after = &line[pos + "math.md ".len()..];
                if !after.starts_with('§') {
                    continue;
                }
                match cited_sections(after) {
                    Some(cited) => {
                        for n in cited {
                            checked += 1;
                            if !sections.contains(&n) {
                                out.push(format!(
                                    "{at}: cites §{n} of math.md, which has no heading `## §{n}.`"
                                ));
                            }
                        }
                    }
                    None => out.push(format!("{at}: a § of math.md without a section number")),
                }
            }
            for (pos, _) in line.match_indices("design.md \"") {
                for name in cited_names(&line[pos + "design.md ".len()..]) {
                    checked += 1;
                    if !headings.contains(&name) {
                        out.push(format!(
                            "{at}: cites design.md \"{name}\", which has no heading `## {name}`"
                        ));
                    }
                }
            }
            if path == THIS_FILE {
                continue;
            }
            for pattern in FORBIDDEN {
                if line.contains(pattern) {
                    out.push(format!(
                        "{at}: `{pattern}` cites a document outside the repository: {}",
                        line.trim()
                    ));
                }
            }
        }
    }
    (out, checked)
}

#[test]
fn math_md_has_the_nine_sections_in_order() {
    let math_md = fs::read_to_string(workspace_root().join("server/docs/math.md")).unwrap();
    assert_eq!(math_sections(&math_md), (1..=9).collect::<Vec<_>>());
    // Every level-2 heading is a section.
    let level2 = math_md.lines().filter(|l| l.starts_with("## ")).count();
    assert_eq!(
        level2, 9,
        "a `## ` heading of math.md that is not `## §N. Title`"
    );
}

#[test]
fn every_citation_resolves_inside_the_repository() {
    let root = workspace_root();
    let math_md = fs::read_to_string(root.join("server/docs/math.md")).unwrap();
    let design_md = fs::read_to_string(root.join("server/docs/design.md")).unwrap();
    let mut files = Vec::new();
    sources(&root, &root, &mut files);
    assert!(
        files.iter().any(|(p, _)| p == THIS_FILE),
        "the walk must see the workspace ({} files)",
        files.len()
    );
    let (problems, checked) = problems(&files, &math_md, &design_md);
    eprintln!(
        "{} files, {checked} citations of math.md and design.md checked",
        files.len()
    );
    assert!(
        checked > 100,
        "only {checked} citations found: is the walk right?"
    );
    assert!(problems.is_empty(), "\n{}", problems.join("\n"));
}

#[test]
fn citations_are_parsed_as_written() {
    assert_eq!(cited_sections("§3 predict"), Some(vec![3]));
    assert_eq!(cited_sections("§3's formula"), Some(vec![3]));
    assert_eq!(cited_sections("§5-§6)"), Some(vec![5, 6]));
    assert_eq!(cited_sections("§4-6."), Some(vec![4, 5, 6]));
    assert_eq!(cited_sections("§1, §2 and §4: closed"), Some(vec![1, 2, 4]));
    assert_eq!(cited_sections("§4, ν = 1/2)"), Some(vec![4]));
    assert_eq!(cited_sections("§N"), None);
    assert_eq!(cited_names("\"Storage\"): every"), vec!["Storage"]);
    assert_eq!(
        cited_names("\"Data flow\", \"Time\")."),
        vec!["Data flow", "Time"]
    );
    assert_eq!(
        cited_names("\"Safety, in layers\"), so"),
        vec!["Safety, in layers"]
    );
}

/// The check can fail: a citation of a section or heading that does not exist, an old citation,
/// and a section number missing from the page are each reported.
#[test]
fn a_citation_without_its_heading_is_reported() {
    let math_md = "# M\n\n## §1. One\n\ntext\n\n## §3. Three\n";
    let design_md = "# D\n\n## Storage\n\n## Safety, in layers\n";
    let file = |text: &str| vec![("a/b.rs".to_string(), text.to_string())];

    let (ok, checked) = problems(
        &file("// math.md §1, design.md \"Storage\", math.md §3\n"),
        math_md,
        design_md,
    );
    assert!(ok.is_empty(), "{ok:?}");
    assert_eq!(checked, 3);

    let (bad, _) = problems(&file("//! (math.md §2)\n"), math_md, design_md);
    assert_eq!(bad.len(), 1, "{bad:?}");
    assert!(
        bad[0].contains("a/b.rs:1") && bad[0].contains("§2"),
        "{bad:?}"
    );

    let (bad, _) = problems(&file("/// math.md §1-§3\n"), math_md, design_md);
    assert_eq!(bad.len(), 1, "the range's §2: {bad:?}");

    let (bad, _) = problems(&file("x\n// design.md \"Time\"\n"), math_md, design_md);
    assert_eq!(bad.len(), 1, "{bad:?}");
    assert!(
        bad[0].contains("a/b.rs:2") && bad[0].contains("Time"),
        "{bad:?}"
    );

    let old = format!("// {} §4\n", "MATH");
    let (bad, _) = problems(&file(&old), math_md, design_md);
    assert_eq!(bad.len(), 1, "{bad:?}");
}
