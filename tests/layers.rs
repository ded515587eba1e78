//! The layer order of `lib.rs`: every top-level module imports only modules
//! of the layers below its own. The test reads `src/**/*.rs` (outside
//! `#[cfg(test)]` items and `*_tests.rs` files, where tests may use anything),
//! finds every `crate::X` path and `use crate::{X, ...}` group, and fails,
//! naming the file and the line, on an import of a module beside or above.
//! It also checks that `lib.rs`'s layer table states the same order.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Bottom first; a module may import the modules of the layers before its own.
const LAYERS: &[&[&str]] = &[
    &["simd"],
    &["geometry", "track"],
    &["rig_file", "stream"],
    &["sim", "bag", "camera", "publish"],
    &["pipeline"],
    &["config"],
    &["service", "experiment"],
    &["cli", "bench"],
];

fn layer_of(module: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&module))
}

/// Whether `c[i]` starts a word (a raw string's `r` may follow a `b`).
fn starts_word(c: &[char], i: usize) -> bool {
    let is_word = |ch: char| ch.is_alphanumeric() || ch == '_';
    i == 0 || !is_word(c[i - 1]) || (c[i - 1] == 'b' && (i == 1 || !is_word(c[i - 2])))
}

/// `text` with comments, string and character literals blanked (newlines
/// kept, so line numbers stay right).
fn blank_comments_and_literals(text: &str) -> String {
    let c: Vec<char> = text.chars().collect();
    let mut out: Vec<char> = Vec::with_capacity(c.len());
    let blank = |ch: char| if ch == '\n' { '\n' } else { ' ' };
    let mut i = 0;
    while i < c.len() {
        let next = c.get(i + 1).copied();
        if c[i] == '/' && next == Some('/') {
            while i < c.len() && c[i] != '\n' {
                out.push(' ');
                i += 1;
            }
        } else if c[i] == '/' && next == Some('*') {
            let mut depth = 0usize;
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    out.extend([' ', ' ']);
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    out.extend([' ', ' ']);
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    out.push(blank(c[i]));
                    i += 1;
                }
            }
        } else if c[i] == 'r' && (next == Some('"') || next == Some('#')) && starts_word(&c, i) {
            // Raw string r"..." or r#"..."#.
            let mut j = i + 1;
            let mut hashes = 0;
            while c.get(j) == Some(&'#') {
                hashes += 1;
                j += 1;
            }
            if c.get(j) != Some(&'"') {
                out.push(c[i]);
                i += 1;
                continue;
            }
            j += 1;
            loop {
                if j >= c.len() {
                    break;
                }
                if c[j] == '"' && (0..hashes).all(|h| c.get(j + 1 + h) == Some(&'#')) {
                    j += 1 + hashes;
                    break;
                }
                j += 1;
            }
            out.extend(c[i..j.min(c.len())].iter().map(|&ch| blank(ch)));
            i = j;
        } else if c[i] == '"' {
            out.push(' ');
            i += 1;
            while i < c.len() && c[i] != '"' {
                if c[i] == '\\' && i + 1 < c.len() {
                    out.push(' ');
                    i += 1;
                }
                out.push(blank(c[i]));
                i += 1;
            }
            out.push(' ');
            i += 1;
        } else if c[i] == '\'' {
            // A character literal ('x', '\n', '\u{..}') or a lifetime ('a).
            if next == Some('\\') {
                let mut j = i + 2;
                while j < c.len() && c[j] != '\'' {
                    j += 1;
                }
                out.extend(c[i..=j.min(c.len() - 1)].iter().map(|&ch| blank(ch)));
                i = j + 1;
            } else if c.get(i + 2) == Some(&'\'') {
                out.extend([' ', ' ', ' ']);
                i += 3;
            } else {
                out.push(c[i]);
                i += 1;
            }
        } else {
            out.push(c[i]);
            i += 1;
        }
    }
    out.into_iter().collect()
}

/// `text` (already without comments and literals) with every item marked
/// `#[cfg(test)]` blanked: its further attributes and the item up to its `;`
/// or its closing brace.
fn blank_test_items(text: &str) -> String {
    let mut c: Vec<char> = text.chars().collect();
    let pattern: Vec<char> = "#[cfg(test)]".chars().collect();
    let mut i = 0;
    while i + pattern.len() <= c.len() {
        if c[i..i + pattern.len()] != pattern[..] {
            i += 1;
            continue;
        }
        let mut j = i;
        let mut depth = 0i32;
        let mut in_body = false;
        while j < c.len() {
            let ch = c[j];
            c[j] = if ch == '\n' { '\n' } else { ' ' };
            j += 1;
            if j <= i + pattern.len() {
                continue;
            }
            match ch {
                '(' | '[' => depth += 1,
                ')' | ']' => depth -= 1,
                '{' => {
                    if depth == 0 {
                        in_body = true;
                    }
                    depth += 1;
                }
                '}' => {
                    depth -= 1;
                    if depth == 0 && in_body {
                        break;
                    }
                }
                ';' if depth == 0 => break,
                _ => {}
            }
        }
        i = j;
    }
    c.into_iter().collect()
}

/// The top-level modules named by `crate::` paths in `text`, with their
/// 1-based line: `crate::a::b` gives `a`; `crate::{a, b::c, d::{e}}` gives
/// `a`, `b` and `d` (`self` is skipped).
fn crate_imports(text: &str) -> Vec<(usize, String)> {
    let code = blank_test_items(&blank_comments_and_literals(text));
    let c: Vec<char> = code.chars().collect();
    let key: Vec<char> = "crate::".chars().collect();
    let line_at = |at: usize| c[..at].iter().filter(|&&ch| ch == '\n').count() + 1;
    let ident = |from: usize| -> (String, usize) {
        let mut j = from;
        while j < c.len() && (c[j].is_alphanumeric() || c[j] == '_') {
            j += 1;
        }
        (c[from..j].iter().collect(), j)
    };
    let skip_ws = |mut j: usize| {
        while j < c.len() && c[j].is_whitespace() {
            j += 1;
        }
        j
    };
    let mut found = Vec::new();
    let mut i = 0;
    while i + key.len() <= c.len() {
        let starts_word = i == 0 || !(c[i - 1].is_alphanumeric() || c[i - 1] == '_');
        if !starts_word || c[i..i + key.len()] != key[..] {
            i += 1;
            continue;
        }
        let mut j = skip_ws(i + key.len());
        if c.get(j) == Some(&'{') {
            // A group: the first identifier of each entry at depth 1.
            let mut depth = 0;
            let mut expect_entry = true;
            while j < c.len() {
                match c[j] {
                    '{' => {
                        depth += 1;
                        expect_entry = depth == 1;
                        j += 1;
                    }
                    '}' => {
                        depth -= 1;
                        j += 1;
                        if depth == 0 {
                            break;
                        }
                    }
                    ',' => {
                        expect_entry = depth == 1;
                        j += 1;
                    }
                    ch if expect_entry && (ch.is_alphabetic() || ch == '_') => {
                        let (name, end) = ident(j);
                        if name != "self" {
                            found.push((line_at(j), name));
                        }
                        expect_entry = false;
                        j = end;
                    }
                    _ => j += 1,
                }
            }
            i = j;
        } else {
            let (name, end) = ident(j);
            if !name.is_empty() {
                found.push((line_at(i), name));
            }
            i = end.max(i + 1);
        }
    }
    found
}

/// Imports of `module` (the file's top-level module) that break the layer
/// order, as `file:line: message`.
fn violations(file: &str, module: &str, text: &str) -> Vec<String> {
    let Some(own) = layer_of(module) else {
        return vec![format!(
            "{file}: module `{module}` is in no layer of tests/layers.rs (add it to LAYERS and to lib.rs's table)"
        )];
    };
    crate_imports(text)
        .into_iter()
        .filter(|(_, target)| target != module)
        .filter_map(|(line, target)| match layer_of(&target) {
            Some(l) if l < own => None,
            Some(l) => Some(format!(
                "{file}:{line}: `{module}` (layer {}) imports `crate::{target}` (layer {}): a module may import only layers below its own",
                own + 1,
                l + 1
            )),
            None => Some(format!(
                "{file}:{line}: `{module}` imports `crate::{target}`, which is in no layer"
            )),
        })
        .collect()
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("directory entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn every_import_goes_down_the_layers() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut problems = Vec::new();
    let mut edges: BTreeMap<String, BTreeMap<String, usize>> = BTreeMap::new();
    let mut checked = 0;
    for path in &files {
        let rel = path.strip_prefix(&src).expect("under src");
        let name = rel.to_string_lossy().to_string();
        // lib.rs declares the modules; main.rs is the binary, outside the library.
        if name == "lib.rs" || name == "main.rs" || name.ends_with("_tests.rs") {
            continue;
        }
        let first = rel.components().next().expect("a component");
        let module = first
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_string();
        let text = std::fs::read_to_string(path).expect("readable source");
        for (_, target) in crate_imports(&text) {
            if target != module {
                *edges
                    .entry(module.clone())
                    .or_default()
                    .entry(target)
                    .or_default() += 1;
            }
        }
        problems.extend(violations(&format!("src/{name}"), &module, &text));
        checked += 1;
    }
    assert!(checked > 50, "only {checked} files read under src/");
    // The graph, for the record (`cargo test --test layers -- --nocapture`).
    for (from, to) in &edges {
        println!("{from} -> {to:?}");
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn lib_doc_states_the_same_layers() {
    let lib = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/lib.rs"))
        .expect("src/lib.rs");
    let mut rows = Vec::new();
    for line in lib.lines() {
        let Some(row) = line.strip_prefix("//! | ") else {
            continue;
        };
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        let Ok(n) = cells[0].parse::<usize>() else {
            continue;
        };
        let modules: Vec<String> = cells[1]
            .split(',')
            .map(|m| m.trim().trim_matches(|ch| "[]`".contains(ch)).to_string())
            .collect();
        rows.push((n, modules));
    }
    let expected: Vec<(usize, Vec<String>)> = LAYERS
        .iter()
        .enumerate()
        .map(|(i, l)| (i + 1, l.iter().map(|m| m.to_string()).collect()))
        .collect();
    assert_eq!(rows, expected, "lib.rs's layer table and LAYERS differ");
    // Every module lib.rs declares is in a layer.
    for line in lib.lines() {
        if let Some(m) = line.strip_prefix("pub mod ") {
            let m = m.trim_end_matches(';');
            assert!(layer_of(m).is_some(), "`{m}` is in no layer");
        }
    }
}

#[test]
fn the_parser_finds_a_forbidden_import() {
    let text = "use crate::track::GrayImage;\n\
                use crate::{config::Rig, self};\n\
                fn f() { let _ = crate::pipeline::MAX; }\n";
    assert_eq!(
        crate_imports(text),
        vec![
            (1, "track".to_string()),
            (2, "config".to_string()),
            (3, "pipeline".to_string())
        ]
    );
    let v = violations("src/geometry/x.rs", "geometry", text);
    assert_eq!(v.len(), 3, "{v:?}");
    assert!(v[1].starts_with("src/geometry/x.rs:2: `geometry`"), "{v:?}");
    assert!(v[1].contains("crate::config"), "{v:?}");
    // From the pipeline the same lines break only the import of itself-or-above.
    assert_eq!(violations("src/pipeline/x.rs", "pipeline", text).len(), 1);
    assert!(violations("src/cli/x.rs", "cli", text).is_empty());
}

#[test]
fn the_parser_reads_groups_and_skips_comments_strings_and_tests() {
    let text = r##"//! Mentions crate::service in a doc comment.
use crate::{
    stream::{FrameSet, PoseSink},
    geometry::rig::Rig,
};
/* crate::service in a block /* nested */ comment */
const S: &str = "crate::service in a string";
const R: &str = r#"crate::service in a raw "string""#;
const C: char = '"';
fn g<'a>(x: &'a str) -> &'a str { x }
#[cfg(test)]
#[path = "x_tests.rs"]
mod tests;
#[cfg(test)]
const TABLE: [[u8; 3]; 1] = [[0, 0, 0]];
#[cfg(test)]
mod more {
    use crate::service::Thing;
    fn h() { if true { crate::cli::x(); } }
}
fn after() { crate::sim::y(); }
"##;
    let found = crate_imports(text);
    assert_eq!(
        found,
        vec![
            (3, "stream".to_string()),
            (4, "geometry".to_string()),
            (21, "sim".to_string())
        ]
    );
    let v = violations("src/publish/x.rs", "publish", text);
    assert_eq!(v.len(), 1, "{v:?}");
    assert!(v[0].starts_with("src/publish/x.rs:21:"), "{v:?}");
    // A module in no layer is reported.
    assert_eq!(violations("src/extra/x.rs", "extra", text).len(), 1);
}
