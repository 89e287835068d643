//! The crate's rooms stay layered: inside `src/kernels/` and `src/data/` no module reaches,
//! through its imports, a module that reaches back to it. A module's imports are read from its
//! source (comments left out): every path through `super::` or the room's own `crate::` path
//! names the sibling it starts with; a folder module is one module to its siblings, and its own
//! files are checked the same way among themselves, its `mod.rs` one of them (a `tests.rs`
//! is part of the file that declares it).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The source of a module: its file, or for a folder module every file under it.
fn sources(path: &Path) -> Vec<PathBuf> {
    if path.is_dir() {
        let mut files = Vec::new();
        for entry in std::fs::read_dir(path).unwrap() {
            files.extend(sources(&entry.unwrap().path()));
        }
        files
    } else if path.extension().is_some_and(|e| e == "rs") {
        vec![path.to_path_buf()]
    } else {
        Vec::new()
    }
}

/// The text with its comments (line, doc and block comments) left out; string literals keep
/// their text, which holds no paths in these rooms.
fn code(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, chars.peek()) {
            ('/', Some('/')) => {
                for c in chars.by_ref() {
                    if c == '\n' {
                        out.push('\n');
                        break;
                    }
                }
            }
            ('/', Some('*')) => {
                chars.next();
                let mut last = ' ';
                for c in chars.by_ref() {
                    if last == '*' && c == '/' {
                        break;
                    }
                    last = c;
                }
            }
            _ => out.push(c),
        }
    }
    out
}

/// The first segment of every path that follows `prefix` in `code`: `prefix name`, and each
/// item of a group `prefix {a, b::c}`.
fn first_segments(code: &str, prefix: &str) -> BTreeSet<String> {
    let identifier = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect()
    };
    let mut names = BTreeSet::new();
    for (at, _) in code.match_indices(prefix) {
        // A longer path that only ends in the prefix (`a::super::`) is not one.
        let before = code[..at].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
            continue;
        }
        let rest = &code[at + prefix.len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let mut depth = 1;
            let mut item_start = true;
            for (i, c) in group.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' => {
                        depth -= 1;
                        if depth == 0 {
                            break;
                        }
                    }
                    ',' if depth == 1 => item_start = true,
                    c if depth == 1 && item_start && !c.is_whitespace() => {
                        names.insert(identifier(&group[i..]));
                        item_start = false;
                    }
                    _ => {}
                }
            }
        } else {
            names.insert(identifier(rest));
        }
    }
    names.remove("");
    names
}

/// The modules of the folder `dir`: file stem or folder name → its sources. `mod.rs` is the
/// module `mod`; `tests.rs` belongs to `mod`.
fn modules(dir: &Path) -> BTreeMap<String, Vec<PathBuf>> {
    let mut modules: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = if path.is_dir() {
            path.file_name().unwrap().to_string_lossy().into_owned()
        } else if path.extension().is_some_and(|e| e == "rs") {
            match path.file_stem().unwrap().to_string_lossy().as_ref() {
                "tests" => "mod".into(),
                stem => stem.into(),
            }
        } else {
            continue;
        };
        modules.entry(name).or_default().extend(sources(&path));
    }
    modules
}

/// Each module of `dir` → the siblings its code names. `room` is the folder's path from the
/// crate root (`kernels`, `kernels::tune`), by which its files may also name siblings.
fn imports(dir: &Path, room: &str) -> BTreeMap<String, BTreeSet<String>> {
    let modules = modules(dir);
    let names: BTreeSet<String> = modules.keys().cloned().collect();
    let crate_path = format!("crate::{room}::");
    modules
        .iter()
        .map(|(name, files)| {
            let mut named = BTreeSet::new();
            for file in files {
                let code = code(&std::fs::read_to_string(file).unwrap());
                // `super::` once for a file of this folder (and for the `mod.rs` of a folder
                // module in it), once more for each folder further down.
                let below = file.parent().unwrap().strip_prefix(dir).unwrap();
                let is_mod = file.file_name().is_some_and(|f| f == "mod.rs");
                let ups = below.components().count() + usize::from(!is_mod);
                let up = "super::".repeat(ups);
                for prefix in [up.as_str(), crate_path.as_str()] {
                    named.extend(first_segments(&code, prefix));
                }
                if name == "mod" {
                    // The folder's own `mod.rs` names its modules by their own names.
                    for prefix in ["use ", "use self::"] {
                        named.extend(first_segments(&code, prefix));
                    }
                } else if ups == 1 {
                    // Anything else a file of the folder names through `super::` lives in its
                    // `mod.rs`.
                    let to_parent = first_segments(&code, "super::")
                        .into_iter()
                        .any(|n| !names.contains(&n) && n != "super");
                    if to_parent && names.contains("mod") {
                        named.insert("mod".into());
                    }
                }
            }
            let named = named
                .into_iter()
                .filter(|n| n != name && names.contains(n))
                .collect();
            (name.clone(), named)
        })
        .collect()
}

/// A circle of imports among the modules, where there is one.
fn circle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        node: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(at) = path.iter().position(|n| n == node) {
            let mut found = path[at..].to_vec();
            found.push(node.to_string());
            return Some(found);
        }
        if done.contains(node) {
            return None;
        }
        path.push(node.to_string());
        for next in graph.get(node).into_iter().flatten() {
            if let Some(found) = visit(next, graph, path, done) {
                return Some(found);
            }
        }
        path.pop();
        done.insert(node.to_string());
        None
    }
    let mut done = BTreeSet::new();
    graph
        .keys()
        .find_map(|node| visit(node, graph, &mut Vec::new(), &mut done))
}

/// Checks `room` (a folder under `src/`) and every folder module inside it.
fn check(room: &str) -> usize {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("src")
        .join(room.replace("::", "/"));
    let graph = imports(&dir, room);
    if let Some(found) = circle(&graph) {
        panic!(
            "an import circle in src/{}: {}",
            room.replace("::", "/"),
            found.join(" → ")
        );
    }
    let mut checked = 1;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            checked += check(&format!("{room}::{name}"));
        }
    }
    checked
}

#[test]
fn no_module_of_the_kernels_or_the_data_reaches_back_to_one_that_imports_it() {
    assert!(check("kernels") >= 2, "kernels/tune/ is checked too");
    check("data");
}

#[test]
fn a_circle_is_found_where_there_is_one() {
    let graph: BTreeMap<String, BTreeSet<String>> = [
        ("a", vec!["b"]),
        ("b", vec!["c"]),
        ("c", vec!["a"]),
        ("d", vec![]),
    ]
    .into_iter()
    .map(|(n, to)| (n.to_string(), to.into_iter().map(String::from).collect()))
    .collect();
    assert_eq!(circle(&graph).unwrap(), ["a", "b", "c", "a"]);
    let layered: BTreeMap<String, BTreeSet<String>> = graph
        .into_iter()
        .map(|(n, to)| (n.clone(), to.into_iter().filter(|t| *t > n).collect()))
        .collect();
    assert_eq!(circle(&layered), None);
    let text = "use super::{geometry::Geometry, plan::{Pass, Plan}};\n\
                // super::ignored\nlet x = super::chunking::even_split(1, 1);";
    assert_eq!(
        first_segments(&code(text), "super::"),
        ["chunking", "geometry", "plan"].map(String::from).into()
    );
}
