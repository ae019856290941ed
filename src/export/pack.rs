//! `pack` and `unpack`: a dataset as one `.tar` to hand over, and back.
//!
//! `pack` refuses a dataset that fails verification and writes the manifest, the tombstones,
//! the dataset card and every committed episode (commit record first, then exactly the files
//! it lists), then the shards compacted episodes use (`shard.json` first, then its tables), with
//! fixed metadata (mode 0644, time 0), so packing the same dataset twice gives
//! the same bytes; staging debris and the lock file are left out. `unpack` extracts into a new
//! or empty directory, refusing any entry that is not a plain file or directory (symlinks, hard
//! links, devices) or whose path is absolute or climbs out (`..`), then checks every file
//! against the SHA-256 in its commit record (a full `verify`); on any failure it removes what it
//! extracted, so nothing is left behind — inside the target or outside it.

use std::fs;
use std::io::{BufReader, BufWriter};
use std::path::{Component, Path, PathBuf};

use serde::Serialize;

use super::{ExportError, Result};
use crate::store::{Dataset, manifest};

/// What a pack or unpack did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PackSummary {
    pub path: PathBuf,
    pub episodes: usize,
    pub files: usize,
    pub bytes: u64,
}

fn append_file<W: std::io::Write>(
    builder: &mut tar::Builder<W>,
    src: &Path,
    name: &str,
) -> Result<u64> {
    let file =
        fs::File::open(src).map_err(|e| ExportError::io("opening a file to pack", src, e))?;
    let size = file
        .metadata()
        .map_err(|e| ExportError::io("reading a file's size", src, e))?
        .len();
    let mut header = tar::Header::new_gnu();
    header.set_size(size);
    header.set_mode(0o644);
    header.set_mtime(0);
    header.set_uid(0);
    header.set_gid(0);
    header.set_entry_type(tar::EntryType::Regular);
    builder
        .append_data(&mut header, name, BufReader::new(file))
        .map_err(|e| ExportError::io("adding a file to the archive", src, e))?;
    Ok(size)
}

/// Packs the dataset at `dir` into the new file `out`.
pub fn pack(dir: &Path, out: &Path) -> Result<PackSummary> {
    super::require_verified(dir)?;
    let ds = Dataset::open(dir)?;
    if out.exists() {
        return Err(ExportError::Plan(format!(
            "{} already exists; hint: choose a new file name",
            out.display()
        )));
    }
    let file =
        fs::File::create(out).map_err(|e| ExportError::io("creating the archive", out, e))?;
    let result = (|| {
        let mut builder = tar::Builder::new(BufWriter::with_capacity(1 << 20, file));
        let mut summary = PackSummary {
            path: out.to_path_buf(),
            episodes: ds.episodes().len(),
            ..PackSummary::default()
        };
        let mut add = |builder: &mut tar::Builder<_>, src: PathBuf, name: String| -> Result<()> {
            summary.bytes += append_file(builder, &src, &name)?;
            summary.files += 1;
            Ok(())
        };
        add(
            &mut builder,
            dir.join(manifest::MANIFEST_FILE),
            manifest::MANIFEST_FILE.into(),
        )?;
        let card = dir.join(crate::store::CARD_FILE);
        if card.is_file() {
            add(&mut builder, card, crate::store::CARD_FILE.into())?;
        }
        let deleted = dir.join(manifest::DELETED_DIR);
        if let Ok(entries) = fs::read_dir(&deleted) {
            let mut names: Vec<String> = entries
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.parse::<u64>().is_ok())
                .collect();
            names.sort();
            for n in names {
                add(
                    &mut builder,
                    deleted.join(&n),
                    format!("{}/{n}", manifest::DELETED_DIR),
                )?;
            }
        }
        for record in ds.episodes() {
            let ep = manifest::episode_dir_name(record.episode_id);
            let ep_dir = ds.episode_dir(record.episode_id);
            add(
                &mut builder,
                ep_dir.join(manifest::COMMIT_FILE),
                format!("{}/{ep}/{}", manifest::EPISODES_DIR, manifest::COMMIT_FILE),
            )?;
            for f in &record.files {
                add(
                    &mut builder,
                    ep_dir.join(&f.name),
                    format!("{}/{ep}/{}", manifest::EPISODES_DIR, f.name),
                )?;
            }
        }
        // A compacted dataset's tables: every file of the shards its episodes use.
        for rel in ds.shard_files()? {
            add(&mut builder, dir.join(&rel), rel)?;
        }
        let inner = builder
            .into_inner()
            .map_err(|e| ExportError::io("finishing the archive", out, e))?;
        let file = inner
            .into_inner()
            .map_err(|e| ExportError::io("flushing the archive", out, e.into_error()))?;
        file.sync_all()
            .map_err(|e| ExportError::io("syncing the archive", out, e))?;
        Ok(summary)
    })();
    if result.is_err() {
        let _ = fs::remove_file(out);
    }
    result
}

/// Checks an archive path: relative, no `..`, no root or prefix. Returns it normalised.
fn safe_path(archive: &Path, raw: &Path) -> Result<PathBuf> {
    let mut clean = PathBuf::new();
    for c in raw.components() {
        match c {
            Component::Normal(p) => clean.push(p),
            Component::CurDir => {}
            Component::ParentDir | Component::RootDir | Component::Prefix(_) => {
                return Err(ExportError::bad(
                    archive,
                    format!(
                        "entry {} escapes the target directory; refused",
                        raw.display()
                    ),
                ));
            }
        }
    }
    if clean.as_os_str().is_empty() {
        return Err(ExportError::bad(
            archive,
            format!("entry {:?} has an empty path", raw.display()),
        ));
    }
    Ok(clean)
}

/// Unpacks the archive `tar_path` into `out` (new or empty) and verifies the result.
pub fn unpack(tar_path: &Path, out: &Path) -> Result<PackSummary> {
    let file = fs::File::open(tar_path)
        .map_err(|e| ExportError::io("opening the archive", tar_path, e))?;
    let created = super::create_output_dir(out)?;
    let result = (|| {
        let mut archive = tar::Archive::new(BufReader::with_capacity(1 << 20, file));
        let mut summary = PackSummary {
            path: out.to_path_buf(),
            ..PackSummary::default()
        };
        let entries = archive
            .entries()
            .map_err(|e| ExportError::io("reading the archive", tar_path, e))?;
        for entry in entries {
            let mut entry =
                entry.map_err(|e| ExportError::io("reading an archive entry", tar_path, e))?;
            let raw = entry
                .path()
                .map_err(|e| ExportError::io("reading an entry's path", tar_path, e))?
                .into_owned();
            let rel = safe_path(tar_path, &raw)?;
            let target = out.join(&rel);
            match entry.header().entry_type() {
                tar::EntryType::Regular | tar::EntryType::Continuous => {
                    if let Some(parent) = target.parent() {
                        fs::create_dir_all(parent)
                            .map_err(|e| ExportError::io("creating a directory", parent, e))?;
                    }
                    if target.exists() {
                        return Err(ExportError::bad(
                            tar_path,
                            format!("entry {} appears twice", rel.display()),
                        ));
                    }
                    let mut f = fs::File::create(&target)
                        .map_err(|e| ExportError::io("creating an unpacked file", &target, e))?;
                    summary.bytes += std::io::copy(&mut entry, &mut f)
                        .map_err(|e| ExportError::io("unpacking a file", &target, e))?;
                    summary.files += 1;
                }
                tar::EntryType::Directory => {
                    fs::create_dir_all(&target)
                        .map_err(|e| ExportError::io("creating a directory", &target, e))?;
                }
                other => {
                    return Err(ExportError::bad(
                        tar_path,
                        format!(
                            "entry {} is a {other:?}, not a plain file or directory; refused (links could point outside the target)",
                            rel.display()
                        ),
                    ));
                }
            }
        }
        for sub in [manifest::EPISODES_DIR, manifest::DELETED_DIR] {
            let p = out.join(sub);
            fs::create_dir_all(&p)
                .map_err(|e| ExportError::io("creating a dataset subdirectory", &p, e))?;
        }
        let report = crate::store::verify(out)?;
        if let Some(p) = report.problems.first() {
            return Err(ExportError::bad(
                tar_path,
                format!(
                    "unpacked dataset fails verification ({} problems, first: {}: {})",
                    report.problems.len(),
                    p.path.display(),
                    p.message
                ),
            ));
        }
        summary.episodes = report.episodes_checked;
        Ok(summary)
    })();
    if result.is_err() {
        super::clean_output_dir(out, created);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escaping_paths_are_refused() {
        let a = Path::new("a.tar");
        assert!(safe_path(a, Path::new("../x")).is_err());
        assert!(safe_path(a, Path::new("episodes/../../x")).is_err());
        assert!(safe_path(a, Path::new("/etc/passwd")).is_err());
        assert_eq!(
            safe_path(a, Path::new("./episodes/x")).unwrap(),
            PathBuf::from("episodes/x")
        );
    }
}
