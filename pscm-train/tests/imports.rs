//! No import circles: in every folder of a crate's source, the files and sub-folders use one
//! another in one direction only, so that the folders read as the value chain (data → fit →
//! refine → eval → tune → bench; control and device beside) and each can be understood from
//! those it uses.
//!
//! The test reads the source itself: every `use` tree and every path that starts at `crate`,
//! `super`, `self` or a module a `use` named, outside `#[cfg(test)]` items (tests may use
//! anything) and outside comments and strings. A path resolves to the deepest module it names;
//! an item a folder's `mod.rs` re-exports (`pub use child::Item`) resolves to that child. A
//! folder's own items (those its `mod.rs` defines) are a node of their own, `mod.rs`, beside
//! its children. Each reference gives one edge between the two siblings, under the deepest
//! folder the two ends share, that contain them.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// A module path from the crate root (`["eval", "baselines", "gru"]`).
type ModPath = Vec<String>;

/// One token of Rust source, comments and literals removed.
#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Ident(String),
    PathSep,
    Punct(char),
}

/// Splits source into identifiers, `::` and single punctuation; comments, string, byte-string,
/// raw-string and char literals and lifetimes are dropped. Each token carries its line.
fn tokens(src: &str) -> Vec<(Tok, usize)> {
    let c: Vec<char> = src.chars().collect();
    let mut out = Vec::new();
    let (mut i, mut line) = (0, 1);
    let count_lines = |from: usize, to: usize| c[from..to].iter().filter(|&&x| x == '\n').count();
    while i < c.len() {
        let ch = c[i];
        let next = c.get(i + 1).copied();
        if ch == '\n' {
            line += 1;
            i += 1;
        } else if ch.is_whitespace() {
            i += 1;
        } else if ch == '/' && next == Some('/') {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if ch == '/' && next == Some('*') {
            let (start, mut depth) = (i, 0);
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
            line += count_lines(start, i);
        } else if ch == 'r' && (next == Some('#') || next == Some('"')) && raw_string_at(&c, i) {
            let start = i;
            i += 1;
            let mut hashes = 0;
            while c[i] == '#' {
                hashes += 1;
                i += 1;
            }
            i += 1; // the opening quote
            loop {
                if i >= c.len() {
                    break;
                }
                if c[i] == '"' && (0..hashes).all(|k| c.get(i + 1 + k) == Some(&'#')) {
                    i += 1 + hashes;
                    break;
                }
                i += 1;
            }
            line += count_lines(start, i.min(c.len()));
        } else if ch == '"' || (ch == 'b' && next == Some('"')) {
            let start = i;
            i += if ch == 'b' { 2 } else { 1 };
            while i < c.len() && c[i] != '"' {
                i += if c[i] == '\\' { 2 } else { 1 };
            }
            i += 1;
            line += count_lines(start, i.min(c.len()));
        } else if ch == '\'' {
            // A char literal ('x', '\n', '\u{..}') or a lifetime ('a).
            if next == Some('\\') {
                i += 3; // the quote, the backslash and the escaped character
                while i < c.len() && c[i] != '\'' {
                    i += 1;
                }
                i += 1;
            } else if c.get(i + 2) == Some(&'\'') {
                i += 3;
            } else {
                i += 1;
            }
        } else if ch.is_alphabetic() || ch == '_' {
            let start = i;
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            let word: String = c[start..i].iter().collect();
            let word = word.strip_prefix("r#").map(str::to_string).unwrap_or(word);
            out.push((Tok::Ident(word), line));
        } else if ch.is_ascii_digit() {
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_' || c[i] == '.') {
                i += 1;
            }
        } else if ch == ':' && next == Some(':') {
            out.push((Tok::PathSep, line));
            i += 2;
        } else {
            out.push((Tok::Punct(ch), line));
            i += 1;
        }
    }
    out
}

/// Whether `r` at `i` opens a raw string (`r"`, `r#"`), not an identifier that starts with r.
fn raw_string_at(c: &[char], i: usize) -> bool {
    if i > 0 && (c[i - 1].is_alphanumeric() || c[i - 1] == '_') {
        return false;
    }
    let mut j = i + 1;
    while c.get(j) == Some(&'#') {
        j += 1;
    }
    c.get(j) == Some(&'"')
}

/// Removes `#[cfg(test)]` items: the attribute and the item after it, through its closing brace
/// (or its `;`).
fn without_test_items(toks: Vec<(Tok, usize)>) -> Vec<(Tok, usize)> {
    let is = |t: &Tok, s: &str| matches!(t, Tok::Ident(w) if w == s);
    let p = |t: &Tok, ch: char| *t == Tok::Punct(ch);
    let mut out = Vec::new();
    let mut i = 0;
    while i < toks.len() {
        let cfg_test = i + 6 < toks.len()
            && p(&toks[i].0, '#')
            && p(&toks[i + 1].0, '[')
            && is(&toks[i + 2].0, "cfg")
            && p(&toks[i + 3].0, '(')
            && is(&toks[i + 4].0, "test")
            && p(&toks[i + 5].0, ')')
            && p(&toks[i + 6].0, ']');
        if !cfg_test {
            out.push(toks[i].clone());
            i += 1;
            continue;
        }
        i += 7;
        let mut depth = 0usize;
        while i < toks.len() {
            let t = &toks[i].0;
            i += 1;
            if p(t, '{') {
                depth += 1;
            } else if p(t, '}') {
                depth -= 1;
                if depth == 0 {
                    break;
                }
            } else if p(t, ';') && depth == 0 {
                break;
            }
        }
    }
    out
}

/// A path as written: its segments and the line it starts on.
#[derive(Clone, Debug)]
struct Written {
    segments: Vec<String>,
    line: usize,
}

/// Expands a `use` tree starting at `toks[*i]` (after `use`) into full paths; a `self` leaf
/// names the prefix itself. Stops after the closing `;`.
fn use_tree(
    toks: &[(Tok, usize)],
    i: &mut usize,
    prefix: &[String],
    out: &mut Vec<(Written, String)>,
) {
    let mut path = prefix.to_vec();
    let line = toks.get(*i).map_or(0, |t| t.1);
    loop {
        match toks.get(*i).map(|t| &t.0) {
            Some(Tok::Ident(w)) if w == "as" => {
                *i += 1;
                if let Some(Tok::Ident(alias)) = toks.get(*i).map(|t| &t.0) {
                    let alias = alias.clone();
                    *i += 1;
                    out.push((
                        Written {
                            segments: path.clone(),
                            line,
                        },
                        alias,
                    ));
                }
                return;
            }
            Some(Tok::Ident(w)) => {
                // `self` names the prefix itself: what follows (`as x`, `,`, `}`) binds it.
                if w == "self" && !path.is_empty() {
                    *i += 1;
                    continue;
                }
                path.push(w.clone());
                *i += 1;
            }
            Some(Tok::PathSep) => *i += 1,
            Some(Tok::Punct('{')) => {
                *i += 1;
                loop {
                    match toks.get(*i).map(|t| &t.0) {
                        Some(Tok::Punct('}')) => {
                            *i += 1;
                            return;
                        }
                        Some(Tok::Punct(',')) => *i += 1,
                        None => return,
                        _ => use_tree(toks, i, &path, out),
                    }
                }
            }
            Some(Tok::Punct('*')) => {
                *i += 1;
                out.push((
                    Written {
                        segments: path.clone(),
                        line,
                    },
                    "*".into(),
                ));
                return;
            }
            _ => {
                let name = path.last().cloned().unwrap_or_default();
                out.push((
                    Written {
                        segments: path.clone(),
                        line,
                    },
                    name,
                ));
                return;
            }
        }
    }
}

/// What one file says: the paths it uses, the names its `use`s bind, and (for a `mod.rs` or
/// crate root) which child each re-exported name comes from.
#[derive(Debug, Default)]
struct FileRefs {
    /// Every path used, `use` trees and inline paths alike.
    paths: Vec<Written>,
    /// `pub use child::…::Name` of a folder's own file: Name → child.
    reexports: BTreeMap<String, String>,
    /// Lines of those re-exports (not edges: a re-export is the child's, not the folder's).
    reexport_lines: BTreeSet<usize>,
}

fn read_refs(src: &str) -> FileRefs {
    let toks = without_test_items(tokens(src));
    let mut refs = FileRefs::default();
    let mut aliases: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut i = 0;
    while i < toks.len() {
        let is_use = matches!(&toks[i].0, Tok::Ident(w) if w == "use");
        if is_use {
            let public = i > 0 && matches!(&toks[i - 1].0, Tok::Ident(w) if w == "pub");
            i += 1;
            let mut bound = Vec::new();
            use_tree(&toks, &mut i, &[], &mut bound);
            for (written, name) in bound {
                let first = written.segments.first().cloned().unwrap_or_default();
                if public && first != "crate" && first != "super" && !first.is_empty() {
                    // `pub use child::Item;` (or `self::child::Item`) in a folder's own file.
                    let child = if first == "self" {
                        written.segments.get(1).cloned().unwrap_or_default()
                    } else {
                        first.clone()
                    };
                    refs.reexports.insert(name.clone(), child);
                    refs.reexport_lines.insert(written.line);
                }
                if name != "*" {
                    aliases.insert(name, written.segments.clone());
                }
                refs.paths.push(written);
            }
            continue;
        }
        // An inline path: an identifier followed by `::`, not itself after `::`.
        if let Tok::Ident(w) = &toks[i].0 {
            let after_sep = i > 0 && toks[i - 1].0 == Tok::PathSep;
            let starts_path = toks.get(i + 1).map(|t| &t.0) == Some(&Tok::PathSep);
            if !after_sep && starts_path {
                let line = toks[i].1;
                let mut segments = vec![w.clone()];
                let mut j = i + 1;
                while toks.get(j).map(|t| &t.0) == Some(&Tok::PathSep) {
                    match toks.get(j + 1).map(|t| &t.0) {
                        Some(Tok::Ident(s)) => segments.push(s.clone()),
                        _ => break,
                    }
                    j += 2;
                }
                let head = segments[0].as_str();
                if head == "crate" || head == "super" || head == "self" {
                    refs.paths.push(Written { segments, line });
                } else if let Some(full) = aliases.get(head) {
                    let mut s = full.clone();
                    s.extend(segments.into_iter().skip(1));
                    refs.paths.push(Written { segments: s, line });
                }
                i = j;
                continue;
            }
        }
        i += 1;
    }
    refs
}

/// The modules of one crate: each file's module path, whether it is a folder's own file, and
/// what it references.
struct Crate {
    name: String,
    modules: BTreeMap<ModPath, (PathBuf, bool, FileRefs)>,
}

impl Crate {
    /// Reads every `.rs` file under `src` that belongs to the crate rooted at `root_file`
    /// (`lib.rs` or `main.rs`): the root and the folders and files it declares with `mod`.
    fn read(name: &str, src: &Path, root_file: &str) -> Crate {
        let mut modules = BTreeMap::new();
        let mut pending = vec![(Vec::<String>::new(), src.join(root_file), true)];
        while let Some((path, file, is_folder)) = pending.pop() {
            let text = std::fs::read_to_string(&file)
                .unwrap_or_else(|e| panic!("{}: {e}", file.display()));
            let dir = if path.is_empty() {
                src.to_path_buf()
            } else if is_folder {
                file.parent().unwrap().to_path_buf()
            } else {
                file.with_extension("")
            };
            for child in declared_modules(&text) {
                let mut p = path.clone();
                p.push(child.clone());
                let as_file = dir.join(format!("{child}.rs"));
                let as_folder = dir.join(&child).join("mod.rs");
                if as_file.exists() {
                    pending.push((p, as_file, false));
                } else if as_folder.exists() {
                    pending.push((p, as_folder, true));
                } else {
                    panic!("{}: `mod {child}` has no file", file.display());
                }
            }
            let refs = read_refs(&text);
            modules.insert(path, (file, is_folder, refs));
        }
        Crate {
            name: name.into(),
            modules,
        }
    }

    /// The deepest module `segments` names, relative to module `from`; with the rest of the
    /// path's first segment after it (an item name), if any.
    fn resolve(&self, from: &[String], segments: &[String]) -> Option<ModPath> {
        let (mut at, rest): (ModPath, &[String]) = match segments.first().map(String::as_str) {
            Some("crate") => (Vec::new(), &segments[1..]),
            Some("self") => (from.to_vec(), &segments[1..]),
            Some("super") => {
                let mut at = from.to_vec();
                let mut k = 0;
                while segments.get(k).map(String::as_str) == Some("super") {
                    at.pop()?;
                    k += 1;
                }
                (at, &segments[k..])
            }
            // A path into the crate from a file's own children: `child::Item` in a `use`.
            Some(first) => {
                let mut child = from.to_vec();
                child.push(first.to_string());
                if !self.modules.contains_key(&child) {
                    return None;
                }
                (child, &segments[1..])
            }
            None => return None,
        };
        for s in rest {
            let mut child = at.clone();
            child.push(s.clone());
            if self.modules.contains_key(&child) {
                at = child;
                continue;
            }
            // An item of `at`: re-exported from a child, or `at`'s own.
            if let Some((_, _, refs)) = self.modules.get(&at) {
                if let Some(c) = refs.reexports.get(s) {
                    let mut child = at.clone();
                    child.push(c.clone());
                    if self.modules.contains_key(&child) {
                        at = child;
                    }
                }
            }
            break;
        }
        Some(at)
    }

    /// The edges between siblings, per folder: folder → (from child, to child) → where.
    fn sibling_edges(&self) -> BTreeMap<ModPath, BTreeMap<(String, String), String>> {
        let mut edges: BTreeMap<ModPath, BTreeMap<(String, String), String>> = BTreeMap::new();
        for (module, (file, is_folder, refs)) in &self.modules {
            for w in &refs.paths {
                if refs.reexport_lines.contains(&w.line) {
                    continue;
                }
                let Some(target) = self.resolve(module, &w.segments) else {
                    continue;
                };
                // Both ends as node paths: a folder's own file is its `mod.rs` node.
                let node = |m: &ModPath, folder: bool| {
                    let mut n = m.clone();
                    if folder {
                        n.push("mod.rs".into());
                    }
                    n
                };
                let target_folder = self.modules.get(&target).is_some_and(|m| m.1);
                let a = node(module, *is_folder);
                let b = node(&target, target_folder);
                let common = a.iter().zip(&b).take_while(|(x, y)| x == y).count();
                if common >= a.len() || common >= b.len() {
                    continue; // the same node, or one contains the other
                }
                let (from, to) = (a[common].clone(), b[common].clone());
                let place = format!("{}:{} `{}`", file.display(), w.line, w.segments.join("::"));
                edges
                    .entry(a[..common].to_vec())
                    .or_default()
                    .entry((from, to))
                    .or_insert(place);
            }
        }
        edges
    }
}

/// The names of `mod x;` declarations (not inline `mod x { … }`), tests excluded.
fn declared_modules(src: &str) -> Vec<String> {
    let toks = without_test_items(tokens(src));
    let mut out = Vec::new();
    for w in toks.windows(3) {
        if let (Tok::Ident(m), Tok::Ident(name), Tok::Punct(';')) = (&w[0].0, &w[1].0, &w[2].0) {
            if m == "mod" {
                out.push(name.clone());
            }
        }
    }
    out
}

/// One circle per strongly connected component of more than one node, as `a → b → … → a`
/// with the place of each edge.
fn circles(edges: &BTreeMap<(String, String), String>) -> Vec<String> {
    let nodes: BTreeSet<&String> = edges.keys().flat_map(|(a, b)| [a, b]).collect();
    let reach = |from: &String| {
        let mut seen = BTreeSet::new();
        let mut stack = vec![from.clone()];
        while let Some(n) = stack.pop() {
            for (a, b) in edges.keys() {
                if *a == n && seen.insert(b.clone()) {
                    stack.push(b.clone());
                }
            }
        }
        seen
    };
    let reachable: BTreeMap<&String, BTreeSet<String>> =
        nodes.iter().map(|n| (*n, reach(n))).collect();
    let mut reported = BTreeSet::new();
    let mut out = Vec::new();
    for n in &nodes {
        if !reachable[n].contains(*n) || reported.contains(*n) {
            continue;
        }
        let component: Vec<&String> = nodes
            .iter()
            .copied()
            .filter(|m| reachable[n].contains(*m) && reachable[m].contains(*n))
            .collect();
        let mut text = String::new();
        for ((a, b), place) in edges {
            if component.contains(&a) && component.contains(&b) {
                text.push_str(&format!("\n    {a} → {b}  ({place})"));
            }
        }
        reported.extend(component.iter().map(|m| (*m).clone()));
        out.push(text);
    }
    out
}

fn check(krate: &Crate) -> Vec<String> {
    let mut problems = Vec::new();
    for (folder, edges) in krate.sibling_edges() {
        for c in circles(&edges) {
            let name = if folder.is_empty() {
                format!("{} (crate root)", krate.name)
            } else {
                format!("{}::{}", krate.name, folder.join("::"))
            };
            problems.push(format!("import circle among the modules of {name}:{c}"));
        }
    }
    problems
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// pscm-core is not held to it yet: its model view carries the policy (`ModelRef::policy`)
/// and the policy acts on the model and its state (model → policy → filter → model); breaking
/// that changes the core's API, which the device work is about to do.
#[test]
fn no_folder_of_a_workspace_crate_has_an_import_circle() {
    let root = workspace();
    let crates = [
        ("pscm_train", "pscm-train/src", "lib.rs"),
        ("pscm-train (binary)", "pscm-train/src", "main.rs"),
        ("pscm_firmware_sim", "pscm-firmware-sim/src", "lib.rs"),
        (
            "pscm-firmware-sim (binary)",
            "pscm-firmware-sim/src",
            "main.rs",
        ),
    ];
    let mut problems = Vec::new();
    for (name, src, root_file) in crates {
        let krate = Crate::read(name, &root.join(src), root_file);
        assert!(krate.modules.len() > 1, "{name}: no modules read");
        problems.extend(check(&krate));
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn the_reader_finds_the_circles_it_is_shown() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path();
    let write = |p: &str, s: &str| {
        let f = src.join(p);
        std::fs::create_dir_all(f.parent().unwrap()).unwrap();
        std::fs::write(f, s).unwrap();
    };
    write("lib.rs", "pub mod a;\npub mod b;\npub mod c;\npub mod f;\n");
    // a → b by a `use` tree, b → a by an inline path: a circle at the root.
    write("a.rs", "use crate::{b::{self, Thing}, c};\npub struct A;\n");
    write(
        "b.rs",
        "// crate::c::X in a comment is no edge\npub fn g() { let _ = \"crate::c\"; crate::a::A; }\n",
    );
    // c uses f's re-export of f::y::Y, and nothing uses c: no circle through c.
    write(
        "c.rs",
        "use crate::f::Y;\n#[cfg(test)]\nmod tests { use crate::a::A; }\n",
    );
    // Inside f: x → y through the alias `y`, y → x through `super::x`; mod.rs's own item is
    // used by y, which is no circle (mod.rs uses nothing).
    write(
        "f/mod.rs",
        "pub mod x;\npub mod y;\npub use y::Y;\npub struct Own;\n",
    );
    write("f/x.rs", "use super::y;\nfn h() { y::Y; }\n");
    write(
        "f/y.rs",
        "pub struct Y;\nfn k() { super::x::h; super::Own; }\n",
    );
    let krate = Crate::read("demo", src, "lib.rs");
    let problems = check(&krate);
    assert_eq!(problems.len(), 2, "{problems:#?}");
    assert!(problems[0].contains("demo (crate root)"), "{}", problems[0]);
    assert!(
        problems[0].contains("a → b") && problems[0].contains("b → a"),
        "{}",
        problems[0]
    );
    assert!(!problems[0].contains("c →"), "{}", problems[0]);
    assert!(problems[1].contains("demo::f:"), "{}", problems[1]);
    assert!(
        problems[1].contains("x → y") && problems[1].contains("y → x"),
        "{}",
        problems[1]
    );
    assert!(!problems[1].contains("mod.rs →"), "{}", problems[1]);
    // The re-export resolves to the child: c → f is an edge at the root, into f/y.
    let edges = krate.sibling_edges();
    assert!(edges[&vec![]].contains_key(&("c".to_string(), "f".to_string())));
    assert!(edges[&vec!["f".to_string()]].contains_key(&("y".into(), "mod.rs".into())));
}
