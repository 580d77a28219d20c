//! The house has no loop: the library's top-level modules (`src/<module>.rs`,
//! `src/<module>/`) depend on each other without a circle.
//!
//! Each file of the module tree (from `src/lib.rs`, `mod` by `mod`) is parsed with `syn`,
//! items under `#[cfg(test)]` are set apart, and every path that names another top-level
//! module is an edge: `crate::X…`, `use crate::{X…, Y…}`, `super::…` climbing to the crate
//! root, in code and inside macro calls alike (the tokens are scanned, not only the parsed
//! paths). Names re-exported at the crate root (`crate::Error`) count for the module they come
//! from. Doc comments are not code and do not count. Tests may reach across the layers (a
//! registration test builds its case with `phantom`, as a dev-dependency would), so the
//! circle check is on the library's code; the test code's extra edges are listed when the
//! graph is printed (`cargo test --test modules -- --nocapture`).
//!
//! `cargo modules dependencies --lib --acyclic` answers the same question; it needs
//! rust-analyzer's crates, a long build, where this needs `syn`.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use proc_macro2::{Delimiter, TokenStream, TokenTree};
use quote::ToTokens;

/// from → to → the files (relative to the crate) where `from` names `to`.
type Graph = BTreeMap<String, BTreeMap<String, BTreeSet<String>>>;

#[derive(Default)]
struct House {
    /// The top-level modules, as `src/lib.rs` declares them.
    modules: BTreeSet<String>,
    /// Names `src/lib.rs` re-exports (`pub use error::{Error, Result}`) → their module.
    root_names: BTreeMap<String, String>,
    /// Edges of the library's code.
    code: Graph,
    /// Edges only test code (`#[cfg(test)]`) adds.
    tests: Graph,
    /// Paths that name something at the crate root that is neither a module nor a re-export.
    unresolved: BTreeSet<String>,
    files: usize,
    /// The directory file names are given relative to (the crate's).
    base: PathBuf,
}

fn parse(path: &Path) -> syn::File {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    syn::parse_file(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `#[cfg(test)]`, `#[cfg(all(test, …))]`: the item exists only in test builds.
fn is_test(attrs: &[syn::Attribute]) -> bool {
    attrs.iter().any(|a| {
        if !a.path().is_ident("cfg") {
            return false;
        }
        let Ok(list) = a.meta.require_list() else { return false };
        let words: Vec<String> = flat(list.tokens.clone()).into_iter().filter_map(|t| if let TokenTree::Ident(i) = t { Some(i.to_string()) } else { None }).collect();
        words.first().is_some_and(|w| w == "test" || w == "all") && words.iter().any(|w| w == "test") && !words.iter().any(|w| w == "not" || w == "any")
    })
}

/// Every token, groups opened, depth first.
fn flat(ts: TokenStream) -> Vec<TokenTree> {
    let mut out = Vec::new();
    for t in ts {
        if let TokenTree::Group(g) = &t {
            out.push(t.clone());
            out.extend(flat(g.stream()));
        } else {
            out.push(t);
        }
    }
    out
}

fn is_ident(t: Option<&TokenTree>, s: &str) -> bool {
    matches!(t, Some(TokenTree::Ident(i)) if i == s)
}

fn is_path_sep(ts: &[TokenTree], i: usize) -> bool {
    matches!((ts.get(i), ts.get(i + 1)), (Some(TokenTree::Punct(a)), Some(TokenTree::Punct(b))) if a.as_char() == ':' && b.as_char() == ':')
}

/// The first names of the paths in a `{a::…, b, c::{…}}` group.
fn group_heads(g: &proc_macro2::Group) -> Vec<String> {
    let ts: Vec<TokenTree> = g.stream().into_iter().collect();
    let mut heads = Vec::new();
    let mut at_start = true;
    for t in &ts {
        match t {
            TokenTree::Punct(p) if p.as_char() == ',' => at_start = true,
            TokenTree::Ident(i) if at_start => {
                heads.push(i.to_string());
                at_start = false;
            }
            _ => at_start = false,
        }
    }
    heads
}

/// Names at the crate root that the tokens of one level reach, `depth` levels below it
/// (1 in `src/x.rs`, 2 in `src/x/y.rs`); nested groups are scanned by the caller.
fn root_refs(ts: &[TokenTree], depth: usize) -> Vec<String> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < ts.len() {
        // `crate::` (and `$crate::`), or a run of `super::` that climbs to the root.
        let mut j = None;
        if is_ident(ts.get(i), "crate") && is_path_sep(ts, i + 1) {
            j = Some(i + 3);
        } else if is_ident(ts.get(i), "super") && !(i >= 2 && is_path_sep(ts, i - 2)) {
            let mut k = i;
            let mut supers = 0;
            while is_ident(ts.get(k), "super") && is_path_sep(ts, k + 1) {
                supers += 1;
                k += 3;
            }
            if supers >= depth {
                j = Some(k);
            }
        }
        if let Some(j) = j {
            match ts.get(j) {
                Some(TokenTree::Ident(name)) => out.push(name.to_string()),
                Some(TokenTree::Group(g)) if g.delimiter() == Delimiter::Brace => out.extend(group_heads(g)),
                _ => {}
            }
            i = j;
        } else {
            i += 1;
        }
    }
    out
}

/// `root_refs` over every level of `ts`.
fn all_root_refs(ts: TokenStream, depth: usize) -> Vec<String> {
    let level: Vec<TokenTree> = ts.into_iter().collect();
    let mut out = root_refs(&level, depth);
    for t in &level {
        if let TokenTree::Group(g) = t {
            out.extend(all_root_refs(g.stream(), depth));
        }
    }
    out
}

impl House {
    /// Read the module tree of the crate whose root file is `lib`.
    fn read(lib: &Path) -> House {
        let dir = lib.parent().expect("lib.rs has a directory");
        let mut h = House { base: dir.parent().unwrap_or(dir).to_path_buf(), ..House::default() };
        let root = parse(lib);
        for item in &root.items {
            match item {
                syn::Item::Mod(m) => {
                    h.modules.insert(m.ident.to_string());
                }
                syn::Item::Use(u) => {
                    let mut leaves = Vec::new();
                    use_leaves(&u.tree, None, &mut leaves);
                    h.root_names.extend(leaves);
                }
                _ => {}
            }
        }
        for item in &root.items {
            if let syn::Item::Mod(m) = item {
                let name = m.ident.to_string();
                h.module(m, dir, &[], &name, is_test(&m.attrs));
            }
        }
        h
    }

    /// A `mod` item: inline (its items) or its file (`name.rs`, `name/mod.rs`, `#[path]`).
    fn module(&mut self, m: &syn::ItemMod, dir: &Path, parents: &[String], top: &str, test: bool) {
        let mut path = parents.to_vec();
        path.push(m.ident.to_string());
        if let Some((_, items)) = &m.content {
            self.items(items, &dir.join(m.ident.to_string()), &path, top, test, &dir.join(format!("{}.rs", m.ident)));
            return;
        }
        let explicit = m.attrs.iter().find(|a| a.path().is_ident("path")).and_then(|a| match &a.meta {
            syn::Meta::NameValue(nv) => match &nv.value {
                syn::Expr::Lit(syn::ExprLit { lit: syn::Lit::Str(s), .. }) => Some(dir.join(s.value())),
                _ => None,
            },
            _ => None,
        });
        let name = m.ident.to_string();
        let (file, child_dir) = match explicit {
            Some(f) => {
                let d = f.parent().expect("a file has a directory").to_path_buf();
                (f, d)
            }
            None if dir.join(format!("{name}.rs")).is_file() => (dir.join(format!("{name}.rs")), dir.join(&name)),
            None => (dir.join(&name).join("mod.rs"), dir.join(&name)),
        };
        assert!(file.is_file(), "module {}: no file {}", path.join("::"), file.display());
        self.files += 1;
        let parsed = parse(&file);
        self.items(&parsed.items, &child_dir, &path, top, test || is_test(&parsed.attrs), &file);
    }

    fn items(&mut self, items: &[syn::Item], dir: &Path, path: &[String], top: &str, test: bool, file: &Path) {
        for item in items {
            match item {
                syn::Item::Mod(m) => {
                    let t = test || is_test(&m.attrs);
                    self.module(m, dir, path, top, t);
                }
                _ => {
                    let attrs: &[syn::Attribute] = match item {
                        syn::Item::Const(i) => &i.attrs,
                        syn::Item::Enum(i) => &i.attrs,
                        syn::Item::ExternCrate(i) => &i.attrs,
                        syn::Item::Fn(i) => &i.attrs,
                        syn::Item::ForeignMod(i) => &i.attrs,
                        syn::Item::Impl(i) => &i.attrs,
                        syn::Item::Macro(i) => &i.attrs,
                        syn::Item::Static(i) => &i.attrs,
                        syn::Item::Struct(i) => &i.attrs,
                        syn::Item::Trait(i) => &i.attrs,
                        syn::Item::TraitAlias(i) => &i.attrs,
                        syn::Item::Type(i) => &i.attrs,
                        syn::Item::Union(i) => &i.attrs,
                        syn::Item::Use(i) => &i.attrs,
                        _ => &[],
                    };
                    let t = test || is_test(attrs);
                    let tokens = item.to_token_stream();
                    let refs = all_root_refs(tokens.clone(), path.len());
                    // Inside an impl or a function, test-only parts (a `#[cfg(test)]` method)
                    // are rare; they count as code, the stricter reading.
                    for name in refs {
                        let target = if self.modules.contains(&name) {
                            name
                        } else if let Some(m) = self.root_names.get(&name) {
                            m.clone()
                        } else {
                            self.unresolved.insert(format!("crate::{name} in {}", self.rel(file)));
                            continue;
                        };
                        if target == top {
                            continue;
                        }
                        let f = self.rel(file);
                        let g = if t { &mut self.tests } else { &mut self.code };
                        g.entry(top.to_string()).or_default().entry(target).or_default().insert(f);
                    }
                }
            }
        }
    }

    fn rel(&self, file: &Path) -> String {
        file.strip_prefix(&self.base).unwrap_or(file).display().to_string()
    }

    /// The circles: every strongly connected set of more than one module (Tarjan).
    fn circles(g: &Graph, nodes: &BTreeSet<String>) -> Vec<Vec<String>> {
        struct T<'a> {
            g: &'a Graph,
            index: BTreeMap<&'a str, usize>,
            low: BTreeMap<&'a str, usize>,
            stack: Vec<&'a str>,
            on: BTreeSet<&'a str>,
            out: Vec<Vec<String>>,
        }
        fn visit<'a>(t: &mut T<'a>, v: &'a str) {
            let n = t.index.len();
            t.index.insert(v, n);
            t.low.insert(v, n);
            t.stack.push(v);
            t.on.insert(v);
            if let Some(next) = t.g.get(v) {
                for w in next.keys() {
                    let w = w.as_str();
                    if !t.index.contains_key(w) {
                        visit(t, w);
                        let l = t.low[w].min(t.low[v]);
                        t.low.insert(v, l);
                    } else if t.on.contains(w) {
                        let l = t.index[w].min(t.low[v]);
                        t.low.insert(v, l);
                    }
                }
            }
            if t.low[v] == t.index[v] {
                let mut set = Vec::new();
                while let Some(w) = t.stack.pop() {
                    t.on.remove(w);
                    set.push(w.to_string());
                    if w == v {
                        break;
                    }
                }
                if set.len() > 1 {
                    set.sort();
                    t.out.push(set);
                }
            }
        }
        let mut t = T { g, index: BTreeMap::new(), low: BTreeMap::new(), stack: Vec::new(), on: BTreeSet::new(), out: Vec::new() };
        for v in nodes {
            if !t.index.contains_key(v.as_str()) {
                visit(&mut t, v);
            }
        }
        t.out
    }

    /// The edges inside each circle, with the files that make them.
    fn describe(g: &Graph, circles: &[Vec<String>]) -> String {
        let mut s = String::new();
        for c in circles {
            s += &format!("circle {{{}}}:\n", c.join(", "));
            for a in c {
                for (b, files) in g.get(a).into_iter().flatten() {
                    if c.contains(b) {
                        s += &format!("  {a} -> {b}: {}\n", files.iter().cloned().collect::<Vec<_>>().join(", "));
                    }
                }
            }
        }
        s
    }

    /// Modules in layers: each depends only on the layers before it (the graph must have no
    /// circle).
    fn layers(g: &Graph, nodes: &BTreeSet<String>) -> Vec<Vec<String>> {
        let mut placed: BTreeSet<String> = BTreeSet::new();
        let mut out = Vec::new();
        while placed.len() < nodes.len() {
            let layer: Vec<String> = nodes.iter().filter(|n| !placed.contains(*n) && g.get(*n).is_none_or(|d| d.keys().all(|k| placed.contains(k)))).cloned().collect();
            assert!(!layer.is_empty(), "layers of a graph with a circle");
            placed.extend(layer.iter().cloned());
            out.push(layer);
        }
        out
    }
}

/// The leaves of a `use` tree at the crate root: (name it is known by, first path segment).
fn use_leaves(t: &syn::UseTree, head: Option<&str>, out: &mut Vec<(String, String)>) {
    match t {
        syn::UseTree::Path(p) => {
            let h = head.map(str::to_string).unwrap_or_else(|| p.ident.to_string());
            use_leaves(&p.tree, Some(&h), out)
        }
        syn::UseTree::Name(n) => out.push((n.ident.to_string(), head.map(str::to_string).unwrap_or_else(|| n.ident.to_string()))),
        syn::UseTree::Rename(r) => out.push((r.rename.to_string(), head.map(str::to_string).unwrap_or_else(|| r.ident.to_string()))),
        syn::UseTree::Group(g) => g.items.iter().for_each(|i| use_leaves(i, head, out)),
        syn::UseTree::Glob(_) => {}
    }
}

fn crate_src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

#[test]
fn no_import_circle_between_the_top_level_modules() {
    let h = House::read(&crate_src().join("lib.rs"));
    assert!(h.unresolved.is_empty(), "paths the check cannot place: {:?}", h.unresolved);
    // The check sees the house: every module declared, files below them, known edges.
    assert!(h.modules.len() >= 15 && h.files > h.modules.len(), "{} modules, {} files", h.modules.len(), h.files);
    for (a, b) in [("pipeline", "registration"), ("report", "pipeline"), ("ros", "pipeline"), ("validate", "pipeline")] {
        assert!(h.code.get(a).is_some_and(|d| d.contains_key(b)), "expected edge {a} -> {b} not found");
    }
    let circles = House::circles(&h.code, &h.modules);
    assert!(circles.is_empty(), "import circles between top-level modules:\n{}", House::describe(&h.code, &circles));
    let layers = House::layers(&h.code, &h.modules);
    println!("top-level modules in layers (each uses only the layers above it):");
    for (i, l) in layers.iter().enumerate() {
        println!("  {i}: {}", l.join(", "));
    }
    for (a, deps) in &h.code {
        println!("  {a} -> {}", deps.keys().cloned().collect::<Vec<_>>().join(", "));
    }
    for (a, deps) in &h.tests {
        let extra: Vec<&String> = deps.keys().filter(|b| !h.code.get(a).is_some_and(|d| d.contains_key(*b))).collect();
        if !extra.is_empty() {
            println!("  test code only: {a} -> {}", extra.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "));
        }
    }
}

/// ARCHITECTURE.md's table of layers ("## Dependency direction": `| 3 | `a`, `b` |` rows) is
/// the one the code has.
#[test]
fn architecture_md_shows_the_layers_the_code_has() {
    let h = House::read(&crate_src().join("lib.rs"));
    assert!(House::circles(&h.code, &h.modules).is_empty(), "a circle: see no_import_circle_between_the_top_level_modules");
    let want = House::layers(&h.code, &h.modules);
    let doc = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let section = doc.split("## Dependency direction").nth(1).expect("ARCHITECTURE.md has a section \"## Dependency direction\"");
    let got: Vec<Vec<String>> = section
        .lines()
        .take_while(|l| !l.starts_with("## "))
        .filter_map(|l| {
            let cells: Vec<&str> = l.trim().trim_matches('|').split('|').map(str::trim).collect();
            (cells.len() == 2 && cells[0].parse::<usize>().is_ok()).then(|| {
                let mut layer: Vec<String> = cells[1].split(',').map(|m| m.trim().trim_matches('`').to_string()).collect();
                layer.sort();
                layer
            })
        })
        .collect();
    let show = |l: &[Vec<String>]| l.iter().enumerate().map(|(i, m)| format!("| {i} | {} |", m.iter().map(|x| format!("`{x}`")).collect::<Vec<_>>().join(", "))).collect::<Vec<_>>().join("\n");
    assert_eq!(got, want, "ARCHITECTURE.md's layers differ from the code's; the code's are:\n{}", show(&want));
}

/// The check itself finds a circle where there is one, through each way of naming a module,
/// and not where the only way back is test code or a doc comment.
#[test]
fn the_check_finds_a_planted_circle_and_ignores_tests_and_docs() {
    let d = common::tempdir();
    let w = |rel: &str, text: &str| {
        let p = d.path().join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, text).unwrap();
    };
    let lib = d.path().join("lib.rs");
    let circle_of = |h: &House| House::circles(&h.code, &h.modules);
    // a -> b by `use`, b -> c inside a macro call, c -> a by `super::super`.
    w("lib.rs", "pub mod a;\npub mod b;\npub mod c;\npub use a::Thing;\n");
    w("a.rs", "use crate::{b::B, c};\npub struct Thing;\n");
    w("b.rs", "pub struct B;\nfn f() { println!(\"{}\", crate::c::N); }\n");
    w("c/mod.rs", "pub const N: u8 = 1;\nmod inner;\n");
    w("c/inner.rs", "fn g() -> super::super::a::Thing { super::super::a::Thing }\n");
    let h = House::read(&lib);
    assert_eq!(circle_of(&h), vec![vec!["a".to_string(), "b".into(), "c".into()]]);
    // The way back through a re-export at the root.
    w("c/inner.rs", "fn g() -> crate::Thing { crate::Thing }\n");
    assert_eq!(circle_of(&House::read(&lib)).len(), 1);
    // Only test code and docs go back: no circle; the test edge is kept apart.
    w("c/inner.rs", "/// Like [`crate::a::Thing`].\nfn g() {}\n#[cfg(test)]\nmod tests { fn t() -> crate::a::Thing { crate::a::Thing } }\n");
    let h = House::read(&lib);
    assert!(circle_of(&h).is_empty());
    assert!(h.tests.get("c").is_some_and(|d| d.contains_key("a")));
    assert_eq!(House::layers(&h.code, &h.modules), vec![vec!["c".to_string()], vec!["b".to_string()], vec!["a".to_string()]]);
    // A test file declared `#[cfg(test)] mod tests;` is test code as a whole.
    w("c/inner.rs", "fn g() {}\n#[cfg(test)]\nmod tests;\n");
    w("c/inner/tests.rs", "use crate::a::Thing;\n");
    assert!(circle_of(&House::read(&lib)).is_empty());
}
