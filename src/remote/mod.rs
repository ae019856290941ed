//! `remote`: datasets in S3-compatible object storage (`s3://bucket/prefix`), through the
//! `object_store` crate.
//!
//! A remote dataset has the local layout, one object per file, under its prefix. It is written
//! by `push` (a local dataset's committed episodes, uploaded file by file) with the commit rule
//! of object storage, where nothing can be renamed: an episode's id is first claimed with a
//! conditional put of `claims/ep-<id>` (`If-None-Match: *`), then its files are uploaded under
//! their final names, then its commit record last, again with a conditional put. A reader lists
//! commit records only, so an episode is visible whole or not at all; a killed upload leaves
//! objects that no commit record names (leftovers, which `verify` reports and `--clean`
//! removes) and a claim that keeps its id from being reused. The claim comes first so that a
//! writer that loses a race for an id finds out before it has written a byte under that id.
//!
//! Reading goes through a local mirror (`pull`): the manifest, the tombstones and every
//! committed episode's commit record, and either every file (`PullFiles::All`) or none, a
//! reader then fetching each file the first time it needs it (`RemoteSource`, a
//! `store::FileSource`), so state playback never downloads a video. Each object is checked
//! against its commit record's size and SHA-256 before it is kept; episodes already mirrored
//! unchanged are skipped; `trim_cache` bounds the cache. Every verb then reads the mirror as
//! any local dataset. `verify` re-hashes every remote object instead of trusting the mirror.
//!
//! Credentials, region and endpoint come from the usual `AWS_*` environment variables
//! (`AmazonS3Builder::from_env`); an explicit endpoint (an S3-compatible server) overrides
//! theirs. HTTPS trusts the system's certificates and, as the AWS tools do, those of the PEM
//! bundle `AWS_CA_BUNDLE` names (a server with a certificate of one's own CA). The calls are
//! blocking: each `Remote` owns a small Tokio runtime.

mod cache;
mod pull;
mod push;
mod verify;

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use bytes::Bytes;
use futures_util::{StreamExt, TryStreamExt};
use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey, S3ConditionalPut};
use object_store::path::Path as ObjectPath;
use object_store::{Certificate, ClientOptions};
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload, UpdateVersion};

pub use cache::{TrimSummary, trim_cache};
pub use pull::{FetchCounts, PullFiles, PullSummary, RemoteSource, pull, pull_with};
pub use push::{PushSummary, push, update_in_place};
pub use verify::{RemoteVerifyReport, verify};

use crate::store::StoreError;

/// Requests in flight at once where an operation has several independent ones (an episode's
/// files).
pub const CONCURRENT_REQUESTS: usize = 8;

/// The directory of id claims in a remote dataset: `claims/ep-<12 digits>`.
pub const CLAIMS_DIR: &str = "claims";

/// Errors of remote datasets, in the library's own words; the object's URL comes last.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error("{url:?} is not an object-storage URL: {message}")]
    BadUrl { url: String, message: String },
    #[error("cannot reach the object store for {url}: {source}")]
    Connect {
        url: String,
        source: object_store::Error,
    },
    #[error("{what} failed: {source}: {url}")]
    Object {
        what: &'static str,
        url: String,
        source: object_store::Error,
    },
    #[error("no dataset here (no manifest.json): {url}")]
    NotADataset { url: String },
    #[error(
        "a dataset is already stored here, and it is not this one (its manifest differs): {url}"
    )]
    OtherDataset { url: String },
    #[error("{dir} holds another dataset than {url} (the manifests differ)")]
    MirrorOfOther { url: String, dir: PathBuf },
    #[error(
        "the mirror is in use by another process{holder} and still was after {waited_s} s of waiting; hint: run again once it has finished, set HBL_MIRROR_WAIT_S to wait longer, or pass --cache-dir DIR for a mirror of this command's own: {dir}"
    )]
    MirrorBusy {
        dir: PathBuf,
        holder: String,
        waited_s: u64,
    },
    #[error("{name}={value:?} is not {expected}")]
    BadSetting {
        name: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error(
        "episode {id} was claimed by another writer; this run's episodes from {id} on were not uploaded: {url}"
    )]
    IdTaken { id: u64, url: String },
    #[error("{message}: {url}")]
    Corrupt { message: String, url: String },
    #[error(
        "episode {id} differs from the remote's other than by files added ({message}); only what adds to a committed episode is uploaded over it: {url}"
    )]
    EpisodeDiffers {
        id: u64,
        message: String,
        url: String,
    },
    #[error(
        "the remote's {what} changed while this command ran (another writer); nothing of it was replaced: {url}"
    )]
    Changed { what: &'static str, url: String },
    #[error(
        "another object is where a new file goes (another writer's upload, or a killed one's leftover: hbl store verify lists it, --clean removes it); the episode was not replaced: {url}"
    )]
    InTheWay { url: String },
    #[error(
        "the remote holds reward versions this copy lacks or holds otherwise ({versions}); hint: pull it again; nothing was written: {url}"
    )]
    ManifestBehind { versions: String, url: String },
    #[error(
        "episode {id} is compacted; only loose episodes are uploaded (shards are local files that one writer numbers): {path}"
    )]
    Compacted { id: u64, path: PathBuf },
    #[error("the local dataset fails verification ({count} problems, first: {first}): {path}")]
    LocalDamaged {
        count: usize,
        first: String,
        path: PathBuf,
    },
    #[error("cannot use the certificate bundle AWS_CA_BUNDLE names: {message}: {path}")]
    CaBundle { message: String, path: PathBuf },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{what}: {source}: {path}")]
    Io {
        what: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
}

pub type Result<T, E = RemoteError> = std::result::Result<T, E>;

impl RemoteError {
    fn io(what: &'static str, path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            what,
            path: path.to_path_buf(),
            source,
        }
    }
}

/// `s3://bucket/prefix`, parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RemoteUrl {
    pub bucket: String,
    /// Without leading or trailing slashes; may be empty (the bucket's root).
    pub prefix: String,
}

impl RemoteUrl {
    /// `None` when `text` is not an `s3://` URL at all (a local path).
    pub fn parse(text: &str) -> Option<Result<Self>> {
        let rest = text.strip_prefix("s3://")?;
        let bad = |message: &str| {
            Some(Err(RemoteError::BadUrl {
                url: text.to_string(),
                message: message.to_string(),
            }))
        };
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return bad("it names no bucket (s3://bucket/prefix)");
        }
        let prefix = prefix.trim_matches('/');
        if prefix
            .split('/')
            .any(|part| part == "." || part == ".." || (part.is_empty() && !prefix.is_empty()))
        {
            return bad("its prefix has an empty, '.' or '..' part");
        }
        Some(Ok(Self {
            bucket: bucket.to_string(),
            prefix: prefix.to_string(),
        }))
    }

    /// The URL of `rel` (a path inside the dataset).
    pub fn join(&self, rel: &str) -> String {
        if self.prefix.is_empty() {
            format!("s3://{}/{rel}", self.bucket)
        } else {
            format!("s3://{}/{}/{rel}", self.bucket, self.prefix)
        }
    }
}

impl fmt::Display for RemoteUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.prefix.is_empty() {
            write!(f, "s3://{}", self.bucket)
        } else {
            write!(f, "s3://{}/{}", self.bucket, self.prefix)
        }
    }
}

/// How to reach the object store, beyond the `AWS_*` environment.
#[derive(Debug, Clone, Default)]
pub struct RemoteOptions {
    /// An S3-compatible server's URL (`http://` allowed), instead of AWS's or `AWS_ENDPOINT`.
    pub endpoint: Option<String>,
}

/// A connected remote dataset: blocking calls on objects named relative to its prefix.
/// Calls may come from several threads at once (readers fetching files).
pub struct Remote {
    url: RemoteUrl,
    store: Arc<dyn ObjectStore>,
    runtime: tokio::runtime::Runtime,
}

impl fmt::Debug for Remote {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Remote").field("url", &self.url).finish()
    }
}

/// The HTTP client's options: those the `AWS_*` environment sets (as `from_env` reads them,
/// which `with_client_options` would otherwise replace), plus the certificates of the PEM
/// bundle `AWS_CA_BUNDLE` names as trusted roots beside the system's.
fn client_options() -> Result<ClientOptions> {
    let mut options = ClientOptions::new();
    for (key, value) in std::env::vars() {
        if !key.starts_with("AWS_") {
            continue;
        }
        if let Ok(AmazonS3ConfigKey::Client(key)) = key.to_ascii_lowercase().parse() {
            options = options.with_config(key, value);
        }
    }
    let Some(path) = std::env::var_os("AWS_CA_BUNDLE").filter(|p| !p.is_empty()) else {
        return Ok(options);
    };
    let path = PathBuf::from(path);
    let bad = |message: String| RemoteError::CaBundle {
        message,
        path: path.clone(),
    };
    let pem = std::fs::read(&path).map_err(|e| bad(format!("cannot read it ({e})")))?;
    let certificates = Certificate::from_pem_bundle(&pem)
        .map_err(|e| bad(format!("not PEM certificates ({e})")))?;
    if certificates.is_empty() {
        return Err(bad("it holds no PEM certificate".into()));
    }
    for certificate in certificates {
        options = options.with_root_certificate(certificate);
    }
    Ok(options)
}

/// One object of a listing: its path inside the dataset and when it was written.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Listed {
    pub rel: String,
    pub last_modified: std::time::SystemTime,
}

impl Remote {
    /// Connects to `url` with the `AWS_*` environment and `options`.
    pub fn connect(url: &RemoteUrl, options: &RemoteOptions) -> Result<Self> {
        // HTTPS through rustls on ring (see Cargo.toml); an error only means a provider is
        // installed already.
        #[expect(
            deprecated,
            reason = "ring has no post-quantum key exchange; kept for its build time (Cargo.toml)"
        )]
        let provider = rustls::crypto::ring::default_provider();
        let _ = provider.install_default();
        let mut builder = AmazonS3Builder::from_env()
            .with_client_options(client_options()?)
            .with_bucket_name(&url.bucket)
            .with_conditional_put(S3ConditionalPut::ETagMatch);
        let endpoint = options
            .endpoint
            .clone()
            .or_else(|| std::env::var("AWS_ENDPOINT_URL").ok())
            .or_else(|| std::env::var("AWS_ENDPOINT").ok());
        if let Some(endpoint) = endpoint {
            builder = builder
                .with_allow_http(endpoint.starts_with("http://"))
                .with_endpoint(endpoint);
        }
        if std::env::var_os("AWS_REGION").is_none()
            && std::env::var_os("AWS_DEFAULT_REGION").is_none()
        {
            builder = builder.with_region("us-east-1");
        }
        let store = builder.build().map_err(|source| RemoteError::Connect {
            url: url.to_string(),
            source,
        })?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| RemoteError::io("starting the I/O runtime", Path::new(""), e))?;
        Ok(Self {
            url: url.clone(),
            store: Arc::new(store),
            runtime,
        })
    }

    pub fn url(&self) -> &RemoteUrl {
        &self.url
    }

    fn path(&self, rel: &str) -> ObjectPath {
        if self.url.prefix.is_empty() {
            ObjectPath::from(rel)
        } else {
            ObjectPath::from(format!("{}/{rel}", self.url.prefix))
        }
    }

    fn object_error(
        &self,
        what: &'static str,
        rel: &str,
        source: object_store::Error,
    ) -> RemoteError {
        RemoteError::Object {
            what,
            url: self.url.join(rel),
            source,
        }
    }

    /// The object's bytes, or `None` when there is none.
    pub fn get(&self, rel: &str) -> Result<Option<Bytes>> {
        Ok(self.get_many(&[rel.to_string()])?.pop().flatten())
    }

    /// Bytes `ranges` of an object: one range request each, `CONCURRENT_REQUESTS` at a time, in
    /// the order asked. (Not `ObjectStore::get_ranges`, which fetches ranges less than 1 MiB
    /// apart in one request, the bytes between them included: for a video of a few MiB, most
    /// of the file.)
    pub fn get_ranges(&self, rel: &str, ranges: &[std::ops::Range<u64>]) -> Result<Vec<Bytes>> {
        let path = self.path(rel);
        let fetches = ranges
            .iter()
            .map(|range| self.store.get_range(&path, range.clone()));
        self.runtime
            .block_on(
                futures_util::stream::iter(fetches)
                    .buffered(CONCURRENT_REQUESTS)
                    .try_collect(),
            )
            .map_err(|e| self.object_error("reading parts of an object", rel, e))
    }

    /// The bytes of several objects (`None` where there is none), fetched
    /// `CONCURRENT_REQUESTS` at a time, in the order asked.
    pub fn get_many(&self, rels: &[String]) -> Result<Vec<Option<Bytes>>> {
        let fetches = rels.iter().map(|rel| async move {
            let path = self.path(rel);
            let got = match self.store.get(&path).await {
                Ok(r) => r.bytes().await.map(Some),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(e),
            };
            got.map_err(|e| self.object_error("reading an object", rel, e))
        });
        self.runtime.block_on(
            futures_util::stream::iter(fetches)
                .buffered(CONCURRENT_REQUESTS)
                .try_collect(),
        )
    }

    /// The object's bytes and its ETag, or `None` when there is none.
    pub fn get_tagged(&self, rel: &str) -> Result<Option<(Bytes, Option<String>)>> {
        let path = self.path(rel);
        let got = self.runtime.block_on(async {
            match self.store.get(&path).await {
                Ok(r) => {
                    let etag = r.meta.e_tag.clone();
                    r.bytes().await.map(|b| Some((b, etag)))
                }
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(e),
            }
        });
        got.map_err(|e| self.object_error("reading an object", rel, e))
    }

    /// Replaces an object only while it is still the version `etag` names (`If-Match`);
    /// `false` when it changed since (this call wrote nothing).
    pub fn put_if_match(&self, rel: &str, bytes: Bytes, etag: &str) -> Result<bool> {
        let mode = PutMode::Update(UpdateVersion {
            e_tag: Some(etag.to_string()),
            version: None,
        });
        self.put_conditional(rel, bytes, mode, "replacing an object if unchanged")
    }

    /// A conditional put: `false` when its condition failed (this call wrote nothing).
    fn put_conditional(
        &self,
        rel: &str,
        bytes: Bytes,
        mode: PutMode,
        what: &'static str,
    ) -> Result<bool> {
        let path = self.path(rel);
        let options = PutOptions {
            mode,
            ..PutOptions::default()
        };
        match self
            .runtime
            .block_on(self.store.put_opts(&path, PutPayload::from(bytes), options))
        {
            Ok(_) => Ok(true),
            Err(
                object_store::Error::AlreadyExists { .. }
                | object_store::Error::Precondition { .. },
            ) => Ok(false),
            Err(e) => Err(self.object_error(what, rel, e)),
        }
    }

    /// Writes (or overwrites) several objects, `CONCURRENT_REQUESTS` at a time.
    pub fn put_many(&self, objects: Vec<(String, Bytes)>) -> Result<()> {
        let puts = objects.into_iter().map(|(rel, bytes)| async move {
            let path = self.path(&rel);
            self.store
                .put(&path, PutPayload::from(bytes))
                .await
                .map(|_| ())
                .map_err(|e| self.object_error("writing an object", &rel, e))
        });
        self.runtime.block_on(
            futures_util::stream::iter(puts)
                .buffer_unordered(CONCURRENT_REQUESTS)
                .try_collect::<Vec<()>>(),
        )?;
        Ok(())
    }

    /// Writes (or overwrites) an object.
    pub fn put(&self, rel: &str, bytes: Bytes) -> Result<()> {
        let path = self.path(rel);
        self.runtime
            .block_on(self.store.put(&path, PutPayload::from(bytes)))
            .map(|_| ())
            .map_err(|e| self.object_error("writing an object", rel, e))
    }

    /// Writes an object only if there is none under its name (`If-None-Match: *`); `false` when
    /// one was there already (this call wrote nothing).
    pub fn put_new(&self, rel: &str, bytes: Bytes) -> Result<bool> {
        self.put_conditional(rel, bytes, PutMode::Create, "writing an object if absent")
    }

    /// Writes `bytes` under `rel` unless an object is there: `Written` now, `SameThere` when
    /// the object holds the same bytes (an earlier try of the same writer), `OtherThere` when
    /// it is someone else's.
    fn put_new_or_same(&self, rel: &str, bytes: Bytes) -> Result<PutNew> {
        self.put_new_or(rel, bytes, |there, ours| there == ours)
    }

    /// As `put_new_or_same`, with `same` deciding whether what is there counts as ours.
    fn put_new_or(
        &self,
        rel: &str,
        bytes: Bytes,
        same: impl Fn(&[u8], &[u8]) -> bool,
    ) -> Result<PutNew> {
        if self.put_new(rel, bytes.clone())? {
            return Ok(PutNew::Written);
        }
        match self.get(rel)? {
            Some(there) if same(&there, &bytes) => Ok(PutNew::SameThere),
            _ => Ok(PutNew::OtherThere),
        }
    }

    /// Every object under `rel_dir` (a directory inside the dataset; "" for all), sorted.
    pub fn list(&self, rel_dir: &str) -> Result<Vec<Listed>> {
        let base = self.path(rel_dir);
        let skip = if self.url.prefix.is_empty() {
            0
        } else {
            self.url.prefix.len() + 1
        };
        let listed: std::result::Result<Vec<_>, _> = self.runtime.block_on(
            self.store
                .list(if rel_dir.is_empty() && self.url.prefix.is_empty() {
                    None
                } else {
                    Some(&base)
                })
                .try_collect(),
        );
        let listed = listed.map_err(|e| self.object_error("listing objects", rel_dir, e))?;
        let mut out: Vec<Listed> = listed
            .into_iter()
            .filter_map(|meta| {
                let full = meta.location.to_string();
                full.get(skip..).map(|rel| Listed {
                    rel: rel.to_string(),
                    last_modified: std::time::SystemTime::from(meta.last_modified),
                })
            })
            .collect();
        out.sort_by(|a, b| a.rel.cmp(&b.rel));
        Ok(out)
    }

    /// Removes an object (no error if it is gone already).
    pub fn delete(&self, rel: &str) -> Result<()> {
        let path = self.path(rel);
        match self.runtime.block_on(self.store.delete(&path)) {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.object_error("removing an object", rel, e)),
        }
    }
}

/// What a conditional put found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PutNew {
    Written,
    SameThere,
    OtherThere,
}

/// The cache directory of s3:// mirrors when none is given: `$HBL_CACHE_DIR`, else
/// `$XDG_CACHE_HOME/hbl`, else `~/.cache/hbl` (`None` without any of them).
pub fn default_cache_dir() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("HBL_CACHE_DIR") {
        return Some(PathBuf::from(dir));
    }
    if let Some(dir) = std::env::var_os("XDG_CACHE_HOME") {
        return Some(PathBuf::from(dir).join("hbl"));
    }
    std::env::var_os("HOME").map(|home| PathBuf::from(home).join(".cache").join("hbl"))
}

/// A remote dataset made readable in a local mirror (`open_mirror`).
#[derive(Debug, Clone)]
pub struct OpenedMirror {
    pub dir: PathBuf,
    pub trimmed: TrimSummary,
    pub pulled: PullSummary,
    /// The source registered for a mirror whose files are fetched lazily: what it fetched.
    pub source: Option<Arc<RemoteSource>>,
}

/// Makes `remote` readable as a local dataset: trims the cache under `cache_dir` to
/// `cache_max_bytes`, pulls into the remote's mirror there (`files`), and, when the files are
/// fetched lazily, registers a `RemoteSource` for the mirror so that `Dataset::open` of it
/// fetches what its readers read.
pub fn open_mirror(
    remote: Remote,
    cache_dir: &Path,
    cache_max_bytes: u64,
    files: PullFiles,
    on_episode: &dyn Fn(),
) -> Result<OpenedMirror> {
    let trimmed = trim_cache(cache_dir, cache_max_bytes)?;
    let dir = mirror_dir(cache_dir, remote.url());
    std::fs::create_dir_all(&dir)
        .map_err(|e| RemoteError::io("creating the mirror directory", &dir, e))?;
    let pulled = pull_with(&remote, &dir, files, on_episode)?;
    let source = (files == PullFiles::CommitRecordsOnly).then(|| {
        let source = Arc::new(RemoteSource::new(remote));
        crate::store::register_source(&dir, source.clone());
        source
    });
    Ok(OpenedMirror {
        dir,
        trimmed,
        pulled,
        source,
    })
}

/// The mirror directory of `url` under a cache directory: `<cache>/s3/<bucket>/<prefix>`.
pub fn mirror_dir(cache_dir: &Path, url: &RemoteUrl) -> PathBuf {
    let mut dir = cache_dir.join("s3").join(&url.bucket);
    if url.prefix.is_empty() {
        dir.push("_root");
    } else {
        for part in url.prefix.split('/') {
            dir.push(part);
        }
    }
    dir
}

/// Whether two manifests describe the same dataset: equal but for `provenance`, the commands
/// that changed it (a local append notes itself there), and `reward_versions`, which grow
/// when a copy is reshaped (a push then adds the new versions to the remote's, see `push`).
pub fn same_dataset(a: &[u8], b: &[u8]) -> bool {
    let parse = |bytes: &[u8]| {
        serde_json::from_slice::<serde_json::Value>(bytes)
            .ok()
            .map(|mut v| {
                if let Some(m) = v.as_object_mut() {
                    m.remove("provenance");
                    m.remove("reward_versions");
                }
                v
            })
    };
    match (parse(a), parse(b)) {
        (Some(a), Some(b)) => a == b,
        _ => false,
    }
}

/// The claim object of an episode id.
pub fn claim_rel(id: u64) -> String {
    format!(
        "{CLAIMS_DIR}/{}",
        crate::store::manifest::episode_dir_name(id)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_parse_into_bucket_and_prefix() {
        let u = RemoteUrl::parse("s3://bkt/a/b/").unwrap().unwrap();
        assert_eq!((u.bucket.as_str(), u.prefix.as_str()), ("bkt", "a/b"));
        assert_eq!(u.to_string(), "s3://bkt/a/b");
        assert_eq!(u.join("manifest.json"), "s3://bkt/a/b/manifest.json");
        let root = RemoteUrl::parse("s3://bkt").unwrap().unwrap();
        assert_eq!(root.prefix, "");
        assert_eq!(root.join("x"), "s3://bkt/x");
        assert!(RemoteUrl::parse("data/run").is_none());
        for bad in ["s3://", "s3:///x", "s3://b/a/../c", "s3://b/a//c"] {
            let err = RemoteUrl::parse(bad).unwrap().unwrap_err();
            assert!(matches!(err, RemoteError::BadUrl { .. }), "{bad}: {err}");
        }
        assert_eq!(
            mirror_dir(Path::new("/c"), &u),
            PathBuf::from("/c/s3/bkt/a/b")
        );
    }
}
