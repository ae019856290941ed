//! Who may use whom (ARCHITECTURE.md, "Module rules"), checked on the source text: a module
//! that names a module it must not use fails this test, and so does a library module that
//! prints or parses arguments.

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;

use crate::common::repo_root;

/// Module → modules of hbl it must not use (and external crates, prefixed with `extern:`).
fn rules() -> BTreeMap<&'static str, Vec<&'static str>> {
    BTreeMap::from([
        (
            "spec",
            vec![
                "store",
                "env",
                "sim",
                "rl",
                "hybrid",
                "export",
                "cli",
                "extern:clap",
            ],
        ),
        (
            "store",
            vec!["env", "sim", "rl", "hybrid", "export", "cli", "extern:clap"],
        ),
        (
            "env",
            vec![
                "store",
                "sim",
                "rl",
                "hybrid",
                "export",
                "cli",
                "extern:clap",
            ],
        ),
        (
            "sim",
            vec!["store", "rl", "hybrid", "export", "cli", "extern:clap"],
        ),
        ("record", vec!["hybrid", "export", "cli", "extern:clap"]),
        (
            "rl",
            vec!["sim", "store", "hybrid", "export", "cli", "extern:clap"],
        ),
        ("hybrid", vec!["export", "cli", "extern:clap"]),
        ("export", vec!["rl", "hybrid", "cli", "extern:clap"]),
        ("cli", vec![]),
    ])
}

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The top-level module a source file belongs to (`src/store/video.rs` → `store`).
fn module_of(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).ok()?;
    let first = rel
        .components()
        .next()?
        .as_os_str()
        .to_string_lossy()
        .into_owned();
    let name = first.strip_suffix(".rs").unwrap_or(&first).to_string();
    (name != "lib" && name != "main").then_some(name)
}

/// Lines outside `//` comments, so a doc sentence naming a module is no dependency.
fn code_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.split("//").next().unwrap_or("")))
        .filter(|(_, l)| !l.trim().is_empty())
}

#[test]
fn modules_use_only_what_the_architecture_allows() {
    let src = repo_root().join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let rules = rules();
    let mut violations = Vec::new();
    let mut checked = 0;
    for file in &files {
        let Some(module) = module_of(&src, file) else {
            continue;
        };
        let forbidden = rules.get(module.as_str()).unwrap_or_else(|| {
            panic!(
                "{}: module {module} has no rule in tests/it/architecture.rs and ARCHITECTURE.md",
                file.display()
            )
        });
        let text = fs::read_to_string(file).unwrap();
        for (line_no, line) in code_lines(&text) {
            for f in forbidden {
                let hit = match f.strip_prefix("extern:") {
                    Some(krate) => {
                        line.contains(&format!("{krate}::"))
                            && !line.contains(&format!("crate::{krate}"))
                    }
                    None => {
                        line.contains(&format!("crate::{f}::"))
                            || line.contains(&format!("crate::{f};"))
                            || line.contains(&format!("crate::{{{f}"))
                    }
                };
                if hit {
                    violations.push(format!(
                        "{}:{line_no}: {module} must not use {f}: {}",
                        file.display(),
                        line.trim()
                    ));
                }
            }
            let is_test_file = file.file_name().is_some_and(|n| n == "tests.rs");
            if module != "cli"
                && !is_test_file
                && (line.contains("println!")
                    || line.contains("eprintln!")
                    || line.contains(" print!("))
            {
                violations.push(format!(
                    "{}:{line_no}: only cli prints; libraries log with tracing",
                    file.display()
                ));
            }
        }
        checked += 1;
    }
    assert!(checked >= 10, "found only {checked} source files");
    assert!(
        violations.is_empty(),
        "architecture violations:\n{}",
        violations.join("\n")
    );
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

#[test]
fn architecture_md_names_every_module() {
    let doc = fs::read_to_string(repo_root().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    for module in rules().keys() {
        let present = repo_root().join("src").join(module).exists()
            || repo_root()
                .join("src")
                .join(format!("{module}.rs"))
                .exists();
        if present {
            assert!(
                doc.contains(&format!("`{module}`")),
                "ARCHITECTURE.md does not describe `{module}`"
            );
        }
    }
}
