//! The layout is part of the design (README "Layout", `src/lib.rs`): the folders of `src/`
//! follow the data flow model → data → run → analysis, and each may import only the folders
//! before it, so no folder imports one that imports it back. `error.rs` and `statistics.rs` are
//! leaves that any folder may use and that import nothing of the crate.

use std::path::{Path, PathBuf};

/// Each folder and the folders it may import.
const ALLOWED: [(&str, &[&str]); 4] = [
    ("model", &[]),
    ("data", &["model"]),
    ("run", &["model", "data"]),
    ("analysis", &["model", "data", "run"]),
];
/// Top-level files every folder may use; they import nothing of the crate.
const LEAVES: [&str; 2] = ["error", "statistics"];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The module path of a file under `src/` (`src/model/step/mod.rs` → [model, step]).
fn module_path(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).unwrap();
    let mut parts: Vec<String> = rel
        .iter()
        .map(|s| s.to_str().unwrap().trim_end_matches(".rs").to_string())
        .collect();
    if parts.last().is_some_and(|l| l == "mod") {
        parts.pop();
    }
    parts
}

/// Every top-level module a line of `file` names: `crate::x`, and `super::…::x` chains that
/// climb to the crate root.
fn named_roots(module: &[String], line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let ident = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect()
    };
    for (i, _) in line.match_indices("crate::") {
        // Not part of a longer identifier (`fmc_crate::`).
        let before = line[..i].chars().last();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue;
        }
        out.push(ident(&line[i + "crate::".len()..]));
    }
    let mut rest = line;
    while let Some(i) = rest.find("super::") {
        let mut j = i;
        let mut ups = 0;
        while rest[j..].starts_with("super::") {
            ups += 1;
            j += "super::".len();
        }
        if ups >= module.len() {
            out.push(ident(&rest[j..]));
        }
        rest = &rest[j..];
    }
    out
}

#[test]
fn no_folder_imports_a_folder_after_it_and_the_leaves_import_nothing() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let folders: Vec<&str> = ALLOWED.iter().map(|(f, _)| *f).collect();
    let mut problems = Vec::new();
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut seen_folders = std::collections::BTreeSet::new();
    for file in &files {
        let module = module_path(&src, file);
        let top = module[0].as_str();
        if top == "lib" || top == "main" {
            continue;
        }
        let allowed: &[&str] = match ALLOWED.iter().find(|(f, _)| *f == top) {
            Some((_, a)) => {
                seen_folders.insert(top.to_string());
                a
            }
            None if LEAVES.contains(&top) => &[],
            None => {
                problems.push(format!(
                    "{}: a top-level module outside the folders; put it in one of {folders:?} (or name it a leaf here)",
                    file.display()
                ));
                continue;
            }
        };
        let text = std::fs::read_to_string(file).unwrap();
        for (n, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            for root in named_roots(&module, code) {
                let ok = root == top
                    || allowed.contains(&root.as_str())
                    || (LEAVES.contains(&root.as_str()) && !LEAVES.contains(&top));
                let known = folders.contains(&root.as_str()) || LEAVES.contains(&root.as_str());
                if known && !ok {
                    problems.push(format!(
                        "{}:{}: {top} imports {root}, which it may not (allowed: {allowed:?}): {}",
                        file.display(),
                        n + 1,
                        line.trim()
                    ));
                }
            }
        }
    }
    assert_eq!(
        seen_folders.into_iter().collect::<Vec<_>>(),
        {
            let mut f: Vec<String> = folders.iter().map(|s| s.to_string()).collect();
            f.sort();
            f
        },
        "every folder of the layout exists"
    );
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn the_import_scanner_sees_crate_paths_and_super_chains_to_the_root() {
    let m = |s: &[&str]| s.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    assert_eq!(
        named_roots(&m(&["data", "parquet"]), "use crate::run::cpu::{self};"),
        vec!["run"]
    );
    assert_eq!(
        named_roots(&m(&["data", "parquet"]), "use super::super::run::x;"),
        vec!["run"]
    );
    assert!(named_roots(&m(&["data", "parquet"]), "use super::dataset::x;").is_empty());
    assert!(named_roots(&m(&["data"]), "let x = my_crate::run::y;").is_empty());
}

/// The cells of a Markdown table row (GitHub's rules: `\|` is a pipe inside a cell).
fn cells(line: &str) -> usize {
    let s = line.trim();
    let s = s.strip_prefix('|').unwrap_or(s);
    let s = if s.ends_with('|') && !s.ends_with("\\|") {
        &s[..s.len() - 1]
    } else {
        s
    };
    let mut n = 1;
    let mut prev = ' ';
    for c in s.chars() {
        if c == '|' && prev != '\\' {
            n += 1;
        }
        prev = c;
    }
    n
}

/// Every Markdown file users read: README.md and docs/*.md.
fn user_docs(root: &Path) -> Vec<PathBuf> {
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .collect();
    docs.push(root.join("README.md"));
    docs.sort();
    docs
}

/// Every table of the docs renders as one: a blank line (or a heading) before it, and every row
/// with as many cells as its header; and every path the docs name in backticks or links (docs/,
/// src/, sweeps/, scripts/, tests/, shaders/) is in the repository, none outside it (users never
/// see the files the project was specified from).
#[test]
fn docs_tables_render_and_their_paths_point_into_the_repository() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut bad = Vec::new();
    for f in user_docs(root) {
        let text = std::fs::read_to_string(&f).unwrap();
        let name = f.strip_prefix(root).unwrap().display().to_string();
        let lines: Vec<&str> = text.lines().collect();
        let mut fence = false;
        let mut i = 0;
        while i < lines.len() {
            let l = lines[i];
            if l.starts_with("```") {
                fence = !fence;
            }
            let separator = |s: &str| {
                let t = s.trim();
                t.starts_with('|')
                    && t.contains("---")
                    && t.chars().all(|c| matches!(c, '|' | '-' | ':' | ' '))
            };
            if !fence && l.trim_start().starts_with('|') && lines.get(i + 1).is_some_and(|n| separator(n)) {
                if i > 0 && !lines[i - 1].trim().is_empty() && !lines[i - 1].starts_with('#') {
                    bad.push(format!(
                        "{name}:{}: a table right after text (no blank line)",
                        i + 1
                    ));
                }
                let n = cells(l);
                let mut j = i + 1;
                while j < lines.len() && lines[j].trim_start().starts_with('|') {
                    if cells(lines[j]) != n {
                        bad.push(format!(
                            "{name}:{}: {} cells under a header of {n}",
                            j + 1,
                            cells(lines[j])
                        ));
                    }
                    j += 1;
                }
                i = j;
                continue;
            }
            i += 1;
        }
        if text.contains("MODEL.md") || text.contains("../shared") {
            bad.push(format!(
                "{name}: cites a file outside the repository (MODEL.md, ../shared)"
            ));
        }
        // Paths in backticks or links: `docs/x.md`, (docs/x.md), `src/a/b.rs`, …
        for (k, _) in text.match_indices(['`', '(']) {
            let rest = &text[k + 1..];
            let end = rest.find(['`', ')', ' ', ',', ':', '#']).unwrap_or(rest.len());
            let path = &rest[..end];
            let tracked = ["docs/", "src/", "sweeps/", "scripts/", "tests/", "shaders/"];
            if !tracked.iter().any(|t| path.starts_with(t)) || path.contains(['*', '<', '{']) {
                continue;
            }
            if !root.join(path).exists() {
                bad.push(format!("{name}: names {path}, which is not in the repository"));
            }
        }
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}
