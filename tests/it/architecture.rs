//! Who may use whom (ARCHITECTURE.md, "Module rules"), checked on the parsed source. Every
//! `src/**/*.rs` file is parsed with `syn`; every `use` tree (groups, nested groups, renames,
//! globs, `pub use`) and every path in code (expressions, types, patterns, attributes, and the
//! tokens of macro calls and `macro_rules!` bodies, `$crate` included) that starts with
//! `crate`, `super` or `self` is resolved against the file's module path (inline `mod`s
//! included) to the top-level module it reaches. The table's "may use" column is a whitelist:
//! a module may reach only itself and what its row lists, never the crate root as a whole
//! (`use crate as c`, `use super::*` from a top-level module); std and external crates are
//! free except those its "must not use" column names (clap). A violation fails with the file,
//! the line and the module it must not use. The table itself is read from ARCHITECTURE.md, so
//! the document and the test cannot drift apart; its two columns must partition the modules.
//! Also checked: only `cli` prints (`println!`, `print!`, `eprintln!`, `eprint!`, outside
//! `tests.rs` files), and every file starts with a `//!` paragraph.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

use proc_macro2::{Delimiter, Span, TokenStream, TokenTree};
use syn::visit::Visit;

use crate::common::repo_root;

/// A row of the table: the modules a module may use (`None`: everything) and the external
/// crates it must not use.
#[derive(Debug)]
struct Rule {
    may_use: Option<BTreeSet<String>>,
    forbidden_crates: BTreeSet<String>,
}

/// Backticked names of a table cell (`` `spec`, `env` `` → spec, env) and its bare words
/// (`clap`, `everything`, `—`).
fn cell_names(cell: &str) -> (BTreeSet<String>, Vec<String>) {
    let mut ticked = BTreeSet::new();
    let mut bare = Vec::new();
    for item in cell.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        match item.strip_prefix('`').and_then(|s| s.strip_suffix('`')) {
            Some(name) => {
                ticked.insert(name.to_string());
            }
            None => bare.push(item.to_string()),
        }
    }
    (ticked, bare)
}

/// The "Module rules" table of ARCHITECTURE.md, checked for consistency: for every row but
/// the ones that may use everything, "may use", "must not use" and the module itself
/// partition the modules of the table.
fn rules() -> BTreeMap<String, Rule> {
    let doc = fs::read_to_string(repo_root().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let section = doc
        .split("## Module rules")
        .nth(1)
        .expect("ARCHITECTURE.md has a \"Module rules\" section");
    let mut rows = Vec::new();
    for line in section.lines().skip_while(|l| !l.starts_with('|')) {
        let Some(inner) = line
            .trim()
            .strip_prefix('|')
            .and_then(|l| l.strip_suffix('|'))
        else {
            break;
        };
        let cells: Vec<&str> = inner.split('|').map(str::trim).collect();
        assert_eq!(
            cells.len(),
            3,
            "Module rules row is not `module | may | must not`: {line}"
        );
        if cells[0] == "module" || cells[0].starts_with("---") {
            continue;
        }
        rows.push((cells[0], cells[1], cells[2]));
    }
    let modules: BTreeSet<String> = rows
        .iter()
        .map(|(m, _, _)| m.trim_matches('`').to_string())
        .collect();
    let mut rules = BTreeMap::new();
    for (module, may, must_not) in rows {
        let module = module.trim_matches('`').to_string();
        let (may_mods, may_bare) = cell_names(may);
        let (not_mods, not_bare) = cell_names(must_not);
        let everything = may_bare.iter().any(|w| w == "everything");
        let not_everything_else = not_bare.iter().any(|w| w == "everything else");
        let must_not: BTreeSet<String> = if not_everything_else {
            modules
                .iter()
                .filter(|m| **m != module && !may_mods.contains(*m))
                .cloned()
                .collect()
        } else {
            not_mods
        };
        let forbidden_crates = not_bare
            .into_iter()
            .filter(|w| w != "everything else" && w != "—")
            .collect();
        if !everything {
            let mut union: BTreeSet<String> = may_mods.union(&must_not).cloned().collect();
            union.insert(module.clone());
            assert_eq!(
                union, modules,
                "ARCHITECTURE.md, Module rules, row `{module}`: \"may use\" and \"must not use\" \
                 must name every other module exactly once"
            );
            assert!(
                may_mods.is_disjoint(&must_not),
                "ARCHITECTURE.md, row `{module}` both may and must not use {:?}",
                may_mods.intersection(&must_not).collect::<Vec<_>>()
            );
        }
        let rule = Rule {
            may_use: (!everything).then_some(may_mods),
            forbidden_crates,
        };
        rules.insert(module, rule);
    }
    assert!(
        rules.len() >= 9,
        "Module rules table has only {} rows",
        rules.len()
    );
    rules
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The module path of a source file (`src/store/video/mod.rs` → `store::video`,
/// `src/store/video/reader.rs` → `store::video::reader`); empty for the crate roots.
fn module_path(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).expect("file under src/");
    let mut path: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if let Some(last) = path.pop() {
        let stem = last.strip_suffix(".rs").unwrap_or(&last).to_string();
        let is_root = path.is_empty() && (stem == "lib" || stem == "main");
        if stem != "mod" && !is_root {
            path.push(stem);
        }
    }
    path
}

/// What a path reaches, as far as the module rules care.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Target {
    /// A top-level module of hbl (or a name at the crate root that is not one).
    Module(String),
    /// The crate root itself, through which every module is reachable.
    CrateRoot,
    /// An external crate named by a path's first segment (`clap::Parser`, `::clap::Parser`).
    Extern(String),
}

/// Resolves a path's segments (a glob as `*`) from module `at`. A path that starts with any
/// other name (an external crate, an item in scope, a variable) is `Extern` of that name;
/// `None` only for a `super` above the crate root, which rustc refuses anyway.
fn resolve(at: &[String], segs: &[String], leading_colon: bool) -> Option<Target> {
    let first = segs.first()?;
    if leading_colon {
        return Some(Target::Extern(first.clone()));
    }
    let (base, rest): (&[String], &[String]) = match first.as_str() {
        "crate" => (&[], &segs[1..]),
        "self" => (at, &segs[1..]),
        "super" => {
            let ups = segs.iter().take_while(|s| *s == "super").count();
            (at.get(..at.len().checked_sub(ups)?)?, &segs[ups..])
        }
        _ => return Some(Target::Extern(first.clone())),
    };
    match base.first().or(rest.first()) {
        None => Some(Target::CrateRoot),
        Some(m) if m == "*" => Some(Target::CrateRoot),
        Some(m) => Some(Target::Module(m.clone())),
    }
}

/// One path a file names (a `use` leaf or a path of two segments or more) and what it reaches.
#[derive(Debug)]
struct Reference {
    line: usize,
    target: Target,
    text: String,
}

/// Collects the references of one parsed file.
struct Collector {
    at: Vec<String>,
    refs: Vec<Reference>,
    prints: Vec<usize>,
}

const PRINT_MACROS: [&str; 4] = ["println", "print", "eprintln", "eprint"];

fn line_of(span: Span) -> usize {
    span.start().line
}

impl Collector {
    fn add(&mut self, segs: &[String], leading_colon: bool, span: Span) {
        if let Some(target) = resolve(&self.at, segs, leading_colon) {
            let colon = if leading_colon { "::" } else { "" };
            self.refs.push(Reference {
                line: line_of(span),
                target,
                text: format!("{colon}{}", segs.join("::")),
            });
        }
    }

    /// Every leaf of a `use` tree, with the full path that leads to it.
    fn use_tree(&mut self, tree: &syn::UseTree, prefix: &mut Vec<String>, leading_colon: bool) {
        let leaf = |prefix: &[String], name: String| -> Vec<String> {
            let mut full = prefix.to_vec();
            if name != "self" {
                full.push(name);
            }
            full
        };
        match tree {
            syn::UseTree::Path(p) => {
                prefix.push(p.ident.to_string());
                self.use_tree(&p.tree, prefix, leading_colon);
                prefix.pop();
            }
            syn::UseTree::Name(n) => {
                let full = leaf(prefix, n.ident.to_string());
                self.add(&full, leading_colon, n.ident.span());
            }
            syn::UseTree::Rename(r) => {
                let full = leaf(prefix, r.ident.to_string());
                self.add(&full, leading_colon, r.ident.span());
            }
            syn::UseTree::Glob(g) => {
                let full = leaf(prefix, "*".to_string());
                self.add(&full, leading_colon, g.star_token.spans[0]);
            }
            syn::UseTree::Group(g) => {
                for tree in &g.items {
                    self.use_tree(tree, prefix, leading_colon);
                }
            }
        }
    }

    /// Paths and prints inside unparsed tokens (macro arguments, `macro_rules!` bodies,
    /// attribute arguments such as `derive(clap::Parser)`). A `use` inside them
    /// (`$crate::{a, b}`) is read as a use tree.
    fn tokens(&mut self, tokens: TokenStream) {
        let tts: Vec<TokenTree> = tokens.into_iter().collect();
        let colon =
            |i: usize| matches!(tts.get(i), Some(TokenTree::Punct(p)) if p.as_char() == ':');
        for (i, tt) in tts.iter().enumerate() {
            let id = match tt {
                TokenTree::Group(g) => {
                    self.tokens(g.stream());
                    continue;
                }
                TokenTree::Ident(id) => id,
                TokenTree::Punct(_) | TokenTree::Literal(_) => continue,
            };
            let name = id.to_string();
            let bang = matches!(tts.get(i + 1), Some(TokenTree::Punct(p)) if p.as_char() == '!');
            if bang && PRINT_MACROS.contains(&name.as_str()) {
                self.prints.push(line_of(id.span()));
            }
            // Only the head of a path, not a segment after `a::`; `::clap` is a head.
            let after_colons = i >= 2 && colon(i - 1) && colon(i - 2);
            let leading_colon =
                after_colons && !matches!(tts.get(i.wrapping_sub(3)), Some(TokenTree::Ident(_)));
            if after_colons && !leading_colon {
                continue;
            }
            let mut segs = vec![name];
            let mut j = i + 1;
            while colon(j) && colon(j + 1) {
                match tts.get(j + 2) {
                    Some(TokenTree::Ident(next)) => segs.push(next.to_string()),
                    Some(TokenTree::Group(g)) if g.delimiter() == Delimiter::Brace => {
                        let tree: TokenStream = tts[i..j + 3].iter().cloned().collect();
                        // A group with `$x` fragments is no use tree: it is read token
                        // by token below, and its prefix, if it names a module, here.
                        match syn::parse2::<syn::UseTree>(tree) {
                            Ok(tree) => self.use_tree(&tree, &mut Vec::new(), leading_colon),
                            Err(_) if segs.len() >= 2 => self.add(&segs, leading_colon, id.span()),
                            Err(e) => panic!(
                                "line {}: `{}::{{..}}` in a macro is not a use tree: {e}",
                                line_of(id.span()),
                                segs.join("::")
                            ),
                        }
                        segs.clear();
                        break;
                    }
                    _ => break,
                }
                j += 3;
            }
            if segs.len() >= 2 || (leading_colon && !segs.is_empty()) {
                self.add(&segs, leading_colon, id.span());
            }
        }
    }
}

impl<'ast> Visit<'ast> for Collector {
    fn visit_item_use(&mut self, item: &'ast syn::ItemUse) {
        for attr in &item.attrs {
            self.visit_attribute(attr);
        }
        self.use_tree(&item.tree, &mut Vec::new(), item.leading_colon.is_some());
    }

    fn visit_item_mod(&mut self, item: &'ast syn::ItemMod) {
        self.at.push(item.ident.to_string());
        syn::visit::visit_item_mod(self, item);
        self.at.pop();
    }

    fn visit_path(&mut self, path: &'ast syn::Path) {
        let segs: Vec<String> = path.segments.iter().map(|s| s.ident.to_string()).collect();
        // A lone `self`/`super`/`crate` is a value or a scope, not a use of another module.
        if segs.len() >= 2 || path.leading_colon.is_some() {
            let span = path.segments[0].ident.span();
            self.add(&segs, path.leading_colon.is_some(), span);
        }
        syn::visit::visit_path(self, path);
    }

    /// `pub(crate)`, `pub(super)`, `pub(in crate::x)` scope visibility; they use nothing.
    fn visit_vis_restricted(&mut self, _: &'ast syn::VisRestricted) {}

    fn visit_macro(&mut self, mac: &'ast syn::Macro) {
        if let Some(last) = mac.path.segments.last()
            && PRINT_MACROS.contains(&last.ident.to_string().as_str())
        {
            self.prints.push(line_of(last.ident.span()));
        }
        syn::visit::visit_macro(self, mac);
        self.tokens(mac.tokens.clone());
    }

    fn visit_meta_list(&mut self, list: &'ast syn::MetaList) {
        syn::visit::visit_meta_list(self, list);
        self.tokens(list.tokens.clone());
    }
}

/// The violations of one file's source, and how many references to other modules of hbl it
/// checked: `label` names the file in messages, `at` is its module path (its first element the
/// top-level module whose row applies).
fn check_source(
    label: &str,
    at: &[String],
    text: &str,
    rules: &BTreeMap<String, Rule>,
) -> (Vec<String>, usize) {
    let module = &at[0];
    let rule = rules.get(module).unwrap_or_else(|| {
        panic!("{label}: module `{module}` has no row in ARCHITECTURE.md, Module rules")
    });
    let file = syn::parse_file(text).unwrap_or_else(|e| {
        let line = e.span().start().line;
        panic!("{label}:{line}: does not parse: {e}")
    });
    let mut collector = Collector {
        at: at.to_vec(),
        refs: Vec::new(),
        prints: Vec::new(),
    };
    collector.visit_file(&file);
    let may = |m: &String| {
        m == module
            || rule
                .may_use
                .as_ref()
                .is_none_or(|allowed| allowed.contains(m))
    };
    let allowed_list = match &rule.may_use {
        None => "everything".to_string(),
        Some(set) if set.is_empty() => "nothing else of hbl".to_string(),
        Some(set) => set.iter().cloned().collect::<Vec<_>>().join(", "),
    };
    let mut violations = Vec::new();
    let cross = collector
        .refs
        .iter()
        .filter(|r| matches!(&r.target, Target::Module(m) if m != module))
        .count();
    for r in &collector.refs {
        let forbidden = match &r.target {
            Target::Module(m) if !may(m) => {
                let why = if rules.contains_key(m) {
                    ""
                } else {
                    " (not a module of the table)"
                };
                Some(format!("{m}{why}"))
            }
            Target::CrateRoot if rule.may_use.is_some() => Some("the crate root".to_string()),
            Target::Extern(krate) if rule.forbidden_crates.contains(krate) => {
                Some(format!("the crate {krate}"))
            }
            _ => None,
        };
        if let Some(what) = forbidden {
            violations.push(format!(
                "{label}:{}: `{module}` must not use {what} (it may use {allowed_list}): {}",
                r.line, r.text
            ));
        }
    }
    let is_test_file = Path::new(label)
        .file_name()
        .is_some_and(|n| n == "tests.rs");
    if module != "cli" && !is_test_file {
        for line in &collector.prints {
            violations.push(format!(
                "{label}:{line}: only cli prints; libraries log with tracing"
            ));
        }
    }
    (violations, cross)
}

#[test]
fn modules_use_only_what_the_architecture_allows() {
    let src = repo_root().join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let rules = rules();
    let mut violations = Vec::new();
    let mut checked = 0;
    let mut cross_refs = 0;
    for file in &files {
        let at = module_path(&src, file);
        if at.is_empty() {
            continue; // lib.rs declares the modules, main.rs is its own crate
        }
        let text = fs::read_to_string(file).unwrap();
        let label = file
            .strip_prefix(repo_root())
            .unwrap_or(file)
            .display()
            .to_string();
        let (found, cross) = check_source(&label, &at, &text, &rules);
        violations.extend(found);
        cross_refs += cross;
        checked += 1;
    }
    assert!(checked >= 10, "found only {checked} source files");
    // A checker that resolves nothing passes everything: src/ names other modules hundreds of
    // times (about 400 when this was written).
    assert!(
        cross_refs >= 200,
        "only {cross_refs} references to other modules resolved"
    );
    assert!(
        violations.is_empty(),
        "architecture violations:\n{}",
        violations.join("\n")
    );
}

fn at(path: &str) -> Vec<String> {
    path.split("::").map(str::to_string).collect()
}

/// The checker itself: what the old line-by-line reading missed is reported, with its line.
#[test]
fn checker_reports_every_name_of_a_group_and_super_paths() {
    let rules = rules();
    let source = r#"//! A store module that breaks the rules.
use crate::{spec::EnvSpec, rl::Ddqn};
use std::collections::BTreeMap;
use super::reader::Dataset;

fn f() {
    super::super::env::Env::reset();
}
"#;
    let (v, _) = check_source("src/store/x.rs", &at("store::x"), source, &rules);
    assert_eq!(v.len(), 2, "{v:#?}");
    assert!(
        v[0].starts_with("src/store/x.rs:2: `store` must not use rl "),
        "{v:#?}"
    );
    assert!(v[0].ends_with("crate::rl::Ddqn"), "{v:#?}");
    assert!(
        v[1].starts_with("src/store/x.rs:7: `store` must not use env "),
        "{v:#?}"
    );
}

#[test]
fn checker_follows_renames_globs_nesting_inline_paths_and_macros() {
    let rules = rules();
    let cases: [(&str, &str, &str); 11] = [
        (
            "export::a",
            "pub use crate::{store::{self, Dataset}, hybrid as h};",
            "hybrid",
        ),
        ("export::a", "use crate::{spec, record::*};", "record"),
        ("spec", "use super::*;", "the crate root"),
        ("env::a", "use crate as root;", "the crate root"),
        (
            "env::a",
            "fn f() -> crate::store::Dataset { todo!() }",
            "store",
        ),
        (
            "env::a",
            "fn f() { let _ = crate::sim::make_env(\"x\"); }",
            "sim",
        ),
        (
            "env::a",
            "mod m { fn f() { super::super::super::rl::x(); } }",
            "rl",
        ),
        (
            "rl::a",
            "macro_rules! m { () => { $crate::hybrid::X }; }",
            "hybrid",
        ),
        (
            "rl::a",
            "macro_rules! m { () => { use $crate::{env::Env, store::D}; }; }",
            "store",
        ),
        (
            "rl::a",
            "#[derive(clap::Parser)] struct A;",
            "the crate clap",
        ),
        (
            "sim::a",
            "fn f() { tracing::info!(\"{}\", crate::store::FORMAT_VERSION); }",
            "store",
        ),
    ];
    for (module, source, forbidden) in cases {
        let (v, _) = check_source("x.rs", &at(module), source, &rules);
        assert!(
            v.len() == 1 && v[0].contains(&format!("must not use {forbidden} ")),
            "{module}: {source}\n{v:#?}"
        );
    }
    let allowed = [
        (
            "rl::a",
            "use crate::{spec::EnvSpec, env::{Env, Policy}}; use self::b::C; use super::x;",
        ),
        (
            "rl::a",
            "pub(crate) fn f(x: std::vec::Vec<u8>) -> crate::rl::X { Self::g(self) }",
        ),
        (
            "rl::a",
            "pub(super) struct S; pub(in crate::rl) struct T; use ::serde::Serialize;",
        ),
        (
            "cli::a",
            "use crate::{hybrid, export}; use clap::Parser; fn f() { println!(); }",
        ),
    ];
    for (module, source) in allowed {
        let (v, _) = check_source("x.rs", &at(module), source, &rules);
        assert!(v.is_empty(), "{module}: {source}\n{v:#?}");
    }
    let (v, _) = check_source(
        "x.rs",
        &at("store::a"),
        "fn f() { vec![eprintln!()]; }",
        &rules,
    );
    assert_eq!(v.len(), 1, "a print inside a macro call: {v:#?}");
}

#[test]
fn every_module_starts_with_a_doc_paragraph() {
    let src = repo_root().join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let missing: Vec<_> = files
        .iter()
        .filter(|f| {
            !fs::read_to_string(f)
                .unwrap()
                .trim_start()
                .starts_with("//!")
        })
        .map(|f| f.display().to_string())
        .collect();
    assert!(
        missing.is_empty(),
        "files without a //! paragraph: {missing:?}"
    );
}

/// The table has a row for every top-level module in `src/` and none for a module that is
/// not there, and the code map describes each.
#[test]
fn architecture_md_names_every_module() {
    let doc = fs::read_to_string(repo_root().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let src = repo_root().join("src");
    let mut present = BTreeSet::new();
    for entry in fs::read_dir(&src).unwrap() {
        let p = entry.unwrap().path();
        let name = p.file_stem().unwrap().to_string_lossy().into_owned();
        if (p.is_dir() || p.extension().is_some_and(|e| e == "rs"))
            && name != "lib"
            && name != "main"
        {
            present.insert(name);
        }
    }
    let table: BTreeSet<String> = rules().into_keys().collect();
    assert_eq!(
        table, present,
        "ARCHITECTURE.md, Module rules vs the modules in src/"
    );
    for module in &present {
        assert!(
            doc.contains(&format!("### `{module}`")),
            "ARCHITECTURE.md does not describe `{module}`"
        );
    }
}
