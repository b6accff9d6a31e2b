//! The import graph between source files, for the no-cycle rule: a Rust crate's files
//! from the paths they name (`crate::…`, `super::…`, `self::…`, a child module's name),
//! with `pub use` re-exports followed to the file that defines the item; a Python
//! package's files from its `from .x import …` lines, wherever they sit (under
//! `TYPE_CHECKING` or in a function: a cycle there is still a cycle for a reader).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Files (named relative to the crate's or package's root) and who imports whom.
pub struct Graph {
    pub files: Vec<String>,
    pub edges: Vec<BTreeSet<usize>>,
    /// One path that made each edge, for the message.
    pub why: BTreeMap<(usize, usize), String>,
}

impl Graph {
    /// Every strongly connected set of two or more files (Tarjan), each sorted.
    pub fn cycles(&self) -> Vec<Vec<usize>> {
        struct T<'a> {
            g: &'a Graph,
            index: Vec<Option<usize>>,
            low: Vec<usize>,
            stack: Vec<usize>,
            on: Vec<bool>,
            next: usize,
            out: Vec<Vec<usize>>,
        }
        fn visit(t: &mut T, v: usize) {
            t.index[v] = Some(t.next);
            t.low[v] = t.next;
            t.next += 1;
            t.stack.push(v);
            t.on[v] = true;
            for &w in &t.g.edges[v] {
                match t.index[w] {
                    None => {
                        visit(t, w);
                        t.low[v] = t.low[v].min(t.low[w]);
                    }
                    Some(iw) if t.on[w] => t.low[v] = t.low[v].min(iw),
                    _ => {}
                }
            }
            if Some(t.low[v]) == t.index[v] {
                let mut comp = Vec::new();
                loop {
                    let w = t.stack.pop().unwrap();
                    t.on[w] = false;
                    comp.push(w);
                    if w == v {
                        break;
                    }
                }
                if comp.len() > 1 {
                    comp.sort();
                    t.out.push(comp);
                }
            }
        }
        let n = self.files.len();
        let mut t = T {
            g: self,
            index: vec![None; n],
            low: vec![0; n],
            stack: Vec::new(),
            on: vec![false; n],
            next: 0,
            out: Vec::new(),
        };
        for v in 0..n {
            if t.index[v].is_none() {
                visit(&mut t, v);
            }
        }
        t.out.sort();
        t.out
    }

    /// A cycle's files and the edges between them, one per line.
    pub fn describe(&self, comp: &[usize]) -> String {
        let mut s = comp.iter().map(|&i| self.files[i].as_str()).collect::<Vec<_>>().join(", ");
        for &a in comp {
            for &b in &self.edges[a] {
                if comp.contains(&b) {
                    let why = self.why.get(&(a, b)).map(String::as_str).unwrap_or("");
                    s.push_str(&format!("\n    {} -> {} ({why})", self.files[a], self.files[b]));
                }
            }
        }
        s
    }
}

fn sources(dir: &Path, ext: &str, out: &mut Vec<std::path::PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            sources(&p, ext, out);
        } else if p.extension().is_some_and(|x| x == ext) {
            out.push(p);
        }
    }
}

// ---- Rust ----

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Ident(String),
    Path,
    Sym(char),
}

/// The tokens that matter for paths: identifiers, `::` and single symbols, with comments,
/// strings and character literals gone (lifetimes are kept as identifiers' neighbours).
fn tokens(text: &str) -> Vec<Tok> {
    let b: Vec<char> = text.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    let n = b.len();
    while i < n {
        let c = b[i];
        if c == '/' && i + 1 < n && b[i + 1] == '/' {
            while i < n && b[i] != '\n' {
                i += 1;
            }
        } else if c == '/' && i + 1 < n && b[i + 1] == '*' {
            let mut depth = 0;
            while i < n {
                if b[i] == '/' && i + 1 < n && b[i + 1] == '*' {
                    depth += 1;
                    i += 2;
                } else if b[i] == '*' && i + 1 < n && b[i + 1] == '/' {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
        } else if c == '"' || ((c == 'r' || c == 'b') && raw_or_byte_string(&b, i).is_some()) {
            i = skip_string(&b, i);
            out.push(Tok::Sym('"'));
        } else if c == '\'' {
            // A character literal ('x', '\n', '\u{1F600}') or a lifetime ('a).
            if i + 2 < n && b[i + 1] == '\\' {
                i += 2;
                while i < n && b[i] != '\'' {
                    i += 1;
                }
                i += 1;
            } else if i + 2 < n && b[i + 2] == '\'' {
                i += 3;
            } else {
                i += 1;
            }
        } else if c.is_alphabetic() || c == '_' {
            let s = i;
            while i < n && (b[i].is_alphanumeric() || b[i] == '_') {
                i += 1;
            }
            out.push(Tok::Ident(b[s..i].iter().collect()));
        } else if c == ':' && i + 1 < n && b[i + 1] == ':' {
            out.push(Tok::Path);
            i += 2;
        } else {
            if !c.is_whitespace() {
                out.push(Tok::Sym(c));
            }
            i += 1;
        }
    }
    out
}

/// Where a raw or byte string starting at `i` (`r"`, `r#"`, `b"`, `br#"`) opens, if one does.
fn raw_or_byte_string(b: &[char], i: usize) -> Option<()> {
    if i > 0 && (b[i - 1].is_alphanumeric() || b[i - 1] == '_') {
        return None;
    }
    let mut j = i;
    if b.get(j) == Some(&'b') {
        j += 1;
    }
    if b.get(j) == Some(&'r') {
        j += 1;
        while b.get(j) == Some(&'#') {
            j += 1;
        }
    }
    (j > i && b.get(j) == Some(&'"')).then_some(())
}

fn skip_string(b: &[char], mut i: usize) -> usize {
    let mut hashes = 0;
    let mut raw = false;
    while b[i] != '"' {
        if b[i] == 'r' {
            raw = true;
        }
        if b[i] == '#' {
            hashes += 1;
        }
        i += 1;
    }
    i += 1;
    while i < b.len() {
        if b[i] == '\\' && !raw {
            i += 2;
            continue;
        }
        if b[i] == '"' && (0..hashes).all(|k| b.get(i + 1 + k) == Some(&'#')) {
            return i + 1 + hashes;
        }
        i += 1;
    }
    i
}

/// A path named in the source: its segments (`self` as in a use group is kept), in which
/// module scope it was written, and whether a `use` brings it in (then the module's
/// name for it leads to the same file, for its children and, when public, for anyone).
struct Named {
    segs: Vec<String>,
    scope: Vec<String>,
    imported: bool,
    /// The name a `use … as alias` gives it.
    alias: Option<String>,
}

/// Every path in `toks` that starts a `::` chain, with use groups expanded.
fn named_paths(toks: &[Tok], file_scope: &[String]) -> Vec<Named> {
    let mut out = Vec::new();
    let mut inline: Vec<(String, usize)> = Vec::new();
    let mut depth = 0usize;
    let mut i = 0;
    while i < toks.len() {
        match &toks[i] {
            Tok::Ident(k) if k == "mod" => {
                if let (Some(Tok::Ident(name)), Some(Tok::Sym('{'))) = (toks.get(i + 1), toks.get(i + 2)) {
                    depth += 1;
                    inline.push((name.clone(), depth));
                    i += 3;
                    continue;
                }
            }
            Tok::Ident(k) if k == "use" => {
                // A use tree: read it whole (groups included) as paths.
                let scope: Vec<String> =
                    file_scope.iter().cloned().chain(inline.iter().map(|(n, _)| n.clone())).collect();
                let mut j = i + 1;
                let mut prefix = Vec::new();
                if matches!(toks.get(j), Some(Tok::Path)) {
                    j += 1;
                }
                use_tree(toks, &mut j, &mut prefix, &scope, &mut out);
                i = j;
                continue;
            }
            Tok::Sym('{') => depth += 1,
            Tok::Sym('}') => {
                if inline.last().is_some_and(|(_, d)| *d == depth) {
                    inline.pop();
                }
                depth = depth.saturating_sub(1);
            }
            Tok::Ident(first) if matches!(toks.get(i + 1), Some(Tok::Path)) => {
                let after_path = i > 0 && matches!(toks[i - 1], Tok::Path);
                if !after_path {
                    let mut segs = vec![first.clone()];
                    let mut j = i + 1;
                    while matches!(toks.get(j), Some(Tok::Path)) {
                        match toks.get(j + 1) {
                            Some(Tok::Ident(s)) => {
                                segs.push(s.clone());
                                j += 2;
                            }
                            _ => break,
                        }
                    }
                    let scope = file_scope.iter().cloned().chain(inline.iter().map(|(n, _)| n.clone())).collect();
                    out.push(Named { segs, scope, imported: false, alias: None });
                    i = j;
                    continue;
                }
            }
            _ => {}
        }
        i += 1;
    }
    out
}

/// One use tree from `toks[*j]` (after `use`): `a::b::{c, d::e as f, *}`; each leaf a path.
fn use_tree(toks: &[Tok], j: &mut usize, prefix: &mut Vec<String>, scope: &[String], out: &mut Vec<Named>) {
    let base = prefix.len();
    loop {
        match toks.get(*j) {
            Some(Tok::Ident(s)) if s == "as" => {
                *j += 2;
            }
            Some(Tok::Ident(s)) => {
                prefix.push(s.clone());
                *j += 1;
                if matches!(toks.get(*j), Some(Tok::Path)) {
                    *j += 1;
                    continue;
                }
                // `x as y`: the module's name for it is `y`.
                let mut alias = None;
                if matches!(toks.get(*j), Some(Tok::Ident(a)) if a == "as") {
                    if let Some(Tok::Ident(y)) = toks.get(*j + 1) {
                        alias = Some(y.clone());
                    }
                    *j += 2;
                }
                out.push(Named { segs: prefix.clone(), scope: scope.to_vec(), imported: true, alias });
            }
            Some(Tok::Sym('*')) => {
                let mut segs = prefix.clone();
                segs.push("*".into());
                out.push(Named { segs, scope: scope.to_vec(), imported: true, alias: None });
                *j += 1;
            }
            Some(Tok::Sym('{')) => {
                *j += 1;
                loop {
                    let keep = prefix.len();
                    use_tree(toks, j, prefix, scope, out);
                    prefix.truncate(keep);
                    match toks.get(*j) {
                        Some(Tok::Sym(',')) => *j += 1,
                        Some(Tok::Sym('}')) => {
                            *j += 1;
                            break;
                        }
                        None => return,
                        _ => *j += 1,
                    }
                    if matches!(toks.get(*j), Some(Tok::Sym('}'))) {
                        *j += 1;
                        break;
                    }
                }
            }
            _ => {}
        }
        break;
    }
    if matches!(toks.get(*j), Some(Tok::Sym(';'))) && base == 0 {
        *j += 1;
    }
    prefix.truncate(base);
}

/// A path an import stands for, and the module scope it was written in.
type Target = (Vec<String>, Vec<String>);

/// The file graph of one Rust crate whose sources are under `src`.
pub fn rust_crate(src: &Path) -> Graph {
    let mut paths = Vec::new();
    sources(src, "rs", &mut paths);
    paths.sort();
    let files: Vec<String> = paths.iter().map(|p| p.strip_prefix(src).unwrap().display().to_string()).collect();
    // A binary's root beside a library's is a crate of its own, a leaf here.
    let with_lib = files.iter().any(|f| f == "lib.rs");
    let module_of = |f: &str| -> Vec<String> {
        if with_lib && f == "main.rs" {
            return vec!["<main.rs>".into()];
        }
        let mut segs: Vec<String> = f.trim_end_matches(".rs").split('/').map(str::to_string).collect();
        if matches!(segs.last().map(String::as_str), Some("mod" | "lib" | "main")) {
            segs.pop();
        }
        segs
    };
    let modules: BTreeMap<Vec<String>, usize> = files.iter().enumerate().map(|(i, f)| (module_of(f), i)).collect();
    let texts: Vec<String> = paths.iter().map(|p| std::fs::read_to_string(p).unwrap()).collect();
    let named: Vec<Vec<Named>> =
        texts.iter().zip(&files).map(|(t, f)| named_paths(&tokens(t), &module_of(f))).collect();
    // Item names each file defines, for globs.
    let defines: Vec<BTreeSet<String>> = texts
        .iter()
        .map(|t| {
            let toks = tokens(t);
            let kinds = ["fn", "struct", "enum", "trait", "type", "const", "static", "mod", "macro_rules"];
            toks.windows(2)
                .filter_map(|w| match (&w[0], &w[1]) {
                    (Tok::Ident(k), Tok::Ident(n)) if kinds.contains(&k.as_str()) => Some(n.clone()),
                    _ => None,
                })
                .collect()
        })
        .collect();

    // Imports and re-exports: (module, name) → the path it stands for, in the importing scope.
    let mut reexports: BTreeMap<(usize, String), Target> = BTreeMap::new();
    let mut globs: BTreeMap<usize, Vec<Target>> = BTreeMap::new();
    for (fi, list) in named.iter().enumerate() {
        for n in list.iter().filter(|n| n.imported) {
            let last = n.segs.last().unwrap().clone();
            if last == "*" {
                globs.entry(fi).or_default().push((n.segs[..n.segs.len() - 1].to_vec(), n.scope.clone()));
            } else if last == "self" {
                let segs = n.segs[..n.segs.len() - 1].to_vec();
                if let Some(name) = n.alias.clone().or_else(|| segs.last().cloned()) {
                    reexports.insert((fi, name), (segs, n.scope.clone()));
                }
            } else {
                reexports.insert((fi, n.alias.clone().unwrap_or(last)), (n.segs.clone(), n.scope.clone()));
            }
        }
    }

    struct R<'a> {
        modules: &'a BTreeMap<Vec<String>, usize>,
        reexports: &'a BTreeMap<(usize, String), Target>,
        globs: &'a BTreeMap<usize, Vec<Target>>,
        defines: &'a [BTreeSet<String>],
    }
    impl R<'_> {
        /// The file module whose item `segs` (written in `scope`) names, if it is in the crate.
        fn resolve(&self, segs: &[String], scope: &[String], hops: usize) -> Option<usize> {
            if hops > 8 || segs.is_empty() {
                return None;
            }
            let mut base: Vec<String>;
            let mut rest = segs;
            match segs[0].as_str() {
                "crate" => {
                    base = Vec::new();
                    rest = &segs[1..];
                }
                "self" | "super" => {
                    base = scope.to_vec();
                    while let Some(s) = rest.first() {
                        match s.as_str() {
                            "self" => {}
                            "super" => {
                                base.pop();
                            }
                            _ => break,
                        }
                        rest = &rest[1..];
                    }
                }
                first => {
                    // A child module of the scope, named bare (2018 paths).
                    let mut child = scope.to_vec();
                    child.push(first.to_string());
                    if !self.modules.contains_key(&child) {
                        return None;
                    }
                    base = scope.to_vec();
                }
            }
            // The nearest file module at or above the scope when it is an inline module.
            let file_of = |m: &Vec<String>| -> Option<usize> {
                (0..=m.len()).rev().find_map(|k| self.modules.get(&m[..k]).copied())
            };
            for (k, seg) in rest.iter().enumerate() {
                let mut next = base.clone();
                next.push(seg.clone());
                if self.modules.contains_key(&next) {
                    base = next;
                    continue;
                }
                if seg == "self" || seg == "*" {
                    break;
                }
                // An item of `base`: defined there, or re-exported from elsewhere.
                let here = file_of(&base)?;
                if let Some((to, sc)) = self.reexports.get(&(here, seg.clone())) {
                    let mut to = to.clone();
                    to.extend(rest[k + 1..].iter().cloned());
                    // A name for another crate's item (`use placedb_proto::v1 as pb`)
                    // is not a dependency on this file.
                    let internal = matches!(to[0].as_str(), "crate" | "self" | "super") || {
                        let mut child = sc.clone();
                        child.push(to[0].clone());
                        self.modules.contains_key(&child)
                    };
                    return if internal { self.resolve(&to, sc, hops + 1).or(Some(here)) } else { None };
                }
                if !self.defines[here].contains(seg) {
                    for (g, sc) in self.globs.get(&here).into_iter().flatten() {
                        let mut to = g.clone();
                        to.extend(rest[k..].iter().cloned());
                        if let Some(t) = self.resolve(&to, sc, hops + 1) {
                            if t != here {
                                return Some(t);
                            }
                        }
                    }
                }
                return Some(here);
            }
            file_of(&base)
        }
    }
    let r = R { modules: &modules, reexports: &reexports, globs: &globs, defines: &defines };
    let mut edges = vec![BTreeSet::new(); files.len()];
    let mut why = BTreeMap::new();
    for (fi, list) in named.iter().enumerate() {
        for n in list {
            if let Some(to) = r.resolve(&n.segs, &n.scope, 0) {
                if to != fi {
                    edges[fi].insert(to);
                    why.entry((fi, to)).or_insert_with(|| n.segs.join("::"));
                }
            }
        }
    }
    Graph { files, edges, why }
}

// ---- Python ----

/// The file graph of one Python package (its generated `_proto` left out).
pub fn python_package(dir: &Path) -> Graph {
    let mut paths = Vec::new();
    sources(dir, "py", &mut paths);
    paths.retain(|p| !p.strip_prefix(dir).unwrap().starts_with("_proto"));
    paths.sort();
    let files: Vec<String> = paths.iter().map(|p| p.strip_prefix(dir).unwrap().display().to_string()).collect();
    let index: BTreeMap<String, usize> =
        files.iter().enumerate().map(|(i, f)| (f.trim_end_matches(".py").replace('/', "."), i)).collect();
    let mut edges = vec![BTreeSet::new(); files.len()];
    let mut why = BTreeMap::new();
    for (fi, p) in paths.iter().enumerate() {
        let text = std::fs::read_to_string(p).unwrap();
        for line in text.lines() {
            let l = line.trim();
            let Some(rest) = l.strip_prefix("from .") else { continue };
            let (module, names) = rest.split_once(" import ").unwrap_or((rest, ""));
            let targets: Vec<String> = if module.is_empty() {
                // `from . import a, b`: modules of the package, or names from its __init__.
                names
                    .split(',')
                    .map(|n| n.split_whitespace().next().unwrap_or("").trim_matches(['(', ')']).to_string())
                    .map(|n| if index.contains_key(&n) { n } else { "__init__".into() })
                    .collect()
            } else {
                vec![module.to_string()]
            };
            for t in targets {
                if let Some(&to) = index.get(&t) {
                    if to != fi {
                        edges[fi].insert(to);
                        why.entry((fi, to)).or_insert_with(|| l.to_string());
                    }
                }
            }
        }
    }
    Graph { files, edges, why }
}
