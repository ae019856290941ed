//! Dataset locations on the command line: a directory, `file://DIR`, or `s3://bucket/prefix`
//! (object storage, through `hbl::remote`). A verb that reads a dataset reads a remote one
//! through its mirror in the cache directory (pulled first, each object checked); one that
//! writes in place refuses a remote one, naming what to do instead.

use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::remote::{self, PullFiles, Remote, RemoteOptions, RemoteUrl};

/// How to reach object storage: shared by every verb that takes a dataset location.
#[derive(Debug, Clone, clap::Args)]
pub(crate) struct RemoteArgs {
    /// S3-compatible endpoint for s3:// datasets (default: AWS, or $AWS_ENDPOINT_URL).
    #[arg(long, value_name = "URL")]
    endpoint: Option<String>,
    /// Where s3:// datasets are mirrored (default: $HBL_CACHE_DIR, else ~/.cache/hbl).
    #[arg(long, value_name = "DIR")]
    cache_dir: Option<PathBuf>,
    /// Bound on the cache's episode files in MiB: least recently used ones are evicted before
    /// a read (and fetched again when needed).
    #[arg(long, value_name = "MIB", default_value_t = 10240)]
    cache_max_mb: u64,
}

/// A dataset argument, resolved.
pub(crate) enum Location {
    Local(PathBuf),
    Remote(RemoteUrl),
}

impl Location {
    pub(crate) fn parse(arg: &Path) -> anyhow::Result<Self> {
        let text = arg.to_string_lossy();
        if let Some(path) = text.strip_prefix("file://") {
            return Ok(Self::Local(PathBuf::from(path)));
        }
        match RemoteUrl::parse(&text) {
            None => Ok(Self::Local(arg.to_path_buf())),
            Some(url) => Ok(Self::Remote(url?)),
        }
    }
}

impl RemoteArgs {
    pub(crate) fn connect(&self, url: &RemoteUrl) -> anyhow::Result<Remote> {
        let options = RemoteOptions {
            endpoint: self.endpoint.clone(),
        };
        Remote::connect(url, &options).map_err(|e| {
            let hint = match e {
                remote::RemoteError::CaBundle { .. } => {
                    "AWS_CA_BUNDLE names a PEM file of the certificates to trust beside the system's (unset it to trust the system's only)"
                }
                _ => {
                    "credentials come from AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, a server's address from --endpoint"
                }
            };
            anyhow::Error::new(e).context(format!("cannot open {url}; hint: {hint}"))
        })
    }

    fn cache_dir(&self) -> anyhow::Result<PathBuf> {
        self.cache_dir
            .clone()
            .or_else(remote::default_cache_dir)
            .context("no cache directory for s3:// datasets; hint: pass --cache-dir")
    }

    /// The local mirror directory of `url`.
    pub(crate) fn mirror(&self, url: &RemoteUrl) -> anyhow::Result<PathBuf> {
        let dir = remote::mirror_dir(&self.cache_dir()?, url);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create the mirror directory {}", dir.display()))?;
        Ok(dir)
    }

    /// The local directory a new remote dataset is made in before its push: its mirror,
    /// emptied; the remote must hold no dataset yet (else the error says `hint`).
    pub(crate) fn stage_new(&self, remote: &Remote, hint: &str) -> anyhow::Result<PathBuf> {
        let url = remote.url();
        let mirror = self.mirror(url)?;
        if remote.get(crate::store::manifest::MANIFEST_FILE)?.is_some() {
            anyhow::bail!("{url} holds a dataset already; hint: {hint}");
        }
        std::fs::remove_dir_all(&mirror)
            .with_context(|| format!("cannot clear the stale mirror {}", mirror.display()))?;
        Ok(mirror)
    }

    /// The directory to read the dataset `arg` from: itself, or a remote's mirror brought up
    /// to date, every file included (for verbs that read files directly: export).
    pub(crate) fn readable(&self, arg: &Path) -> anyhow::Result<PathBuf> {
        self.readable_with(arg, PullFiles::All)
    }

    /// As `readable`, but a remote's files are fetched when a reader of the store first needs
    /// them (info, stats, playback).
    pub(crate) fn readable_lazily(&self, arg: &Path) -> anyhow::Result<PathBuf> {
        self.readable_with(arg, PullFiles::CommitRecordsOnly)
    }

    fn readable_with(&self, arg: &Path, files: PullFiles) -> anyhow::Result<PathBuf> {
        let url = match Location::parse(arg)? {
            Location::Local(dir) => return Ok(dir),
            Location::Remote(url) => url,
        };
        let remote = self.connect(&url)?;
        let cache = self.cache_dir()?;
        let bar = super::progress::bar(0, "episodes");
        let opened = remote::open_mirror(remote, &cache, self.cache_max_mb << 20, files, &|| {
            bar.inc(1)
        });
        bar.finish_and_clear();
        let opened = opened
            .map_err(object_hint)
            .with_context(|| format!("cannot mirror {url} under {}", cache.display()))?;
        let (t, s) = (&opened.trimmed, &opened.pulled);
        if t.files_removed > 0 {
            tracing::info!(
                "evicted {} cached files ({} of {} bytes kept, --cache-max-mb {})",
                t.files_removed,
                t.bytes_after,
                t.bytes_before,
                self.cache_max_mb
            );
        }
        tracing::info!(
            "mirrored {url}: {} episodes ({} downloaded, {} bytes; {} unchanged)",
            s.episodes,
            s.episodes_downloaded,
            s.bytes_downloaded,
            s.episodes_reused
        );
        Ok(opened.dir)
    }
}

/// Pulls `remote` into `dir` with a progress bar.
pub(crate) fn pull(remote: &Remote, dir: &Path) -> anyhow::Result<remote::PullSummary> {
    let bar = super::progress::bar(0, "episodes");
    let result = remote::pull(remote, dir, &|| bar.inc(1));
    bar.finish_and_clear();
    let s = result
        .map_err(object_hint)
        .with_context(|| format!("cannot mirror {} into {}", remote.url(), dir.display()))?;
    tracing::info!(
        "mirrored {}: {} episodes ({} downloaded, {} bytes; {} unchanged)",
        remote.url(),
        s.episodes,
        s.episodes_downloaded,
        s.bytes_downloaded,
        s.episodes_reused
    );
    Ok(s)
}

/// Pushes `dir` to `remote` with a progress bar.
pub(crate) fn push(dir: &Path, remote: &Remote) -> anyhow::Result<remote::PushSummary> {
    let bar = super::progress::bar(0, "episodes");
    let result = remote::push(dir, remote, &|| bar.inc(1));
    bar.finish_and_clear();
    result
        .map_err(|e| match e {
            remote::RemoteError::IdTaken { .. } => anyhow::Error::new(e).context(
                "another writer committed to this dataset meanwhile; hint: record again with --append (the mirror is brought up to date first)",
            ),
            e => object_hint(e),
        })
        .with_context(|| format!("cannot upload {} to {}", dir.display(), remote.url()))
}

/// A failed request, with where credentials and the server's address come from.
fn object_hint(e: remote::RemoteError) -> anyhow::Error {
    match e {
        remote::RemoteError::Object { .. } if certificate_refused(&e) => {
            anyhow::Error::new(e).context(CERTIFICATE_HINT)
        }
        remote::RemoteError::Object { .. } => anyhow::Error::new(e).context(CREDENTIALS_HINT),
        e => e.into(),
    }
}

/// Whether a cause of `e` is a refused TLS certificate (object_store reports one only in the
/// message of an error deep in its chain: "invalid peer certificate: …").
pub(crate) fn certificate_refused(e: &(dyn std::error::Error + 'static)) -> bool {
    std::iter::successors(Some(e), |e| e.source())
        .any(|cause| cause.to_string().contains("invalid peer certificate"))
}

pub(crate) const CERTIFICATE_HINT: &str = "the object store's TLS certificate is not trusted; hint: a server with a certificate of its own CA needs AWS_CA_BUNDLE=FILE, a PEM file of that CA's certificate";

const CREDENTIALS_HINT: &str = "the object store refused or failed a request; hint: credentials come from AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, the region from AWS_REGION, a server's address from --endpoint or AWS_ENDPOINT_URL";

/// Refuses an `s3://` location for a verb that changes a dataset in place.
pub(crate) fn refuse_remote(arg: &Path, verb: &str) -> anyhow::Result<()> {
    if let Location::Remote(url) = Location::parse(arg)? {
        anyhow::bail!(
            "{verb} changes a dataset in place, which {url} (object storage) does not allow: a remote dataset gains episodes and reward versions only; hint: hbl store pull {url} DIR, then {verb} DIR and hbl store push DIR to a new prefix"
        );
    }
    Ok(())
}
