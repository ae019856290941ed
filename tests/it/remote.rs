//! s3:// datasets against a real S3-protocol server: moto's (`moto_server`, installed into
//! `.venv` by scripts/setup.sh), started on the loopback interface by each test and killed at
//! its end. boto3 (the AWS SDK for Python) is the independent client that looks at, damages and
//! plants objects.

use std::io::{BufRead, BufReader};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use super::common::{hbl_bin, python_bin, python_with, repo_root};

const BUCKET: &str = "hbl-test";

struct S3Server {
    child: Child,
    endpoint: String,
    tmp: tempfile::TempDir,
    /// The CA certificate (PEM) of a server started with TLS, which hbl is told to trust
    /// through `AWS_CA_BUNDLE`.
    ca: Option<PathBuf>,
}

/// Runs `cmd`, which must exit 2 (a refusal); its stderr.
fn refused(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run hbl");
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(2), "{err}");
    err
}

/// Writes a CA (`ca.pem`) and a server certificate it signed for 127.0.0.1 (`cert.pem`,
/// `key.pem`) into `dir`, with the `cryptography` package moto depends on.
fn make_certificates(dir: &Path) {
    python_with(
        &[],
        r#"
import datetime, ipaddress, sys
from pathlib import Path
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID, ExtendedKeyUsageOID
d = Path(sys.argv[1])
now = datetime.datetime.now(datetime.timezone.utc)
def cert(subject, issuer, key, sign_key, ca):
    b = (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer)
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - datetime.timedelta(hours=1))
         .not_valid_after(now + datetime.timedelta(days=1))
         .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if not ca:
        b = (b.add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
             .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False))
    else:
        b = b.add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
            content_commitment=False, key_encipherment=False, data_encipherment=False,
            key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
    return b.sign(sign_key, hashes.SHA256())
ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "hbl test CA")])
ca = cert(ca_name, ca_name, ca_key, ca_key, True)
leaf = cert(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")]), ca_name, key, ca_key, False)
(d / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
(d / "cert.pem").write_bytes(leaf.public_bytes(serialization.Encoding.PEM))
(d / "key.pem").write_bytes(key.private_bytes(serialization.Encoding.PEM,
    serialization.PrivateFormat.TraditionalOpenSSL, serialization.NoEncryption()))
"#,
        &[dir.to_str().unwrap()],
    );
}

impl S3Server {
    fn start() -> Self {
        Self::start_with(false)
    }

    /// A server over HTTPS with a certificate of a CA of the test's own.
    fn start_tls() -> Self {
        Self::start_with(true)
    }

    fn start_with(tls: bool) -> Self {
        let port = TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let tmp = tempfile::tempdir().unwrap();
        let mut args = vec![
            "-H".to_string(),
            "127.0.0.1".into(),
            "-p".into(),
            port.to_string(),
        ];
        if tls {
            make_certificates(tmp.path());
            for (flag, file) in [("-c", "cert.pem"), ("-k", "key.pem")] {
                args.push(flag.into());
                args.push(tmp.path().join(file).to_string_lossy().into_owned());
            }
        }
        let bin = repo_root().join(".venv/bin/moto_server");
        let child = Command::new(&bin)
            .args(&args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| {
                panic!(
                    "start {} (scripts/setup.sh installs moto[server]): {e}",
                    bin.display()
                )
            });
        let start = Instant::now();
        while TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "moto_server did not listen on port {port} within 60 s"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        let scheme = if tls { "https" } else { "http" };
        let ca = tls.then(|| tmp.path().join("ca.pem"));
        let server = Self {
            child,
            endpoint: format!("{scheme}://127.0.0.1:{port}"),
            tmp,
            ca,
        };
        server.boto("s3.create_bucket(Bucket=BUCKET)");
        server
    }

    fn url(&self, prefix: &str) -> String {
        format!("s3://{BUCKET}/{prefix}")
    }

    fn env(&self, cmd: &mut Command) {
        cmd.env("AWS_ACCESS_KEY_ID", "testing")
            .env("AWS_SECRET_ACCESS_KEY", "testing")
            .env("AWS_REGION", "us-east-1")
            .env("AWS_ENDPOINT_URL", &self.endpoint)
            .env("HBL_CACHE_DIR", self.tmp.path().join("cache"));
        if let Some(ca) = &self.ca {
            cmd.env("AWS_CA_BUNDLE", ca);
        }
    }

    fn command(&self, args: &[&str]) -> Command {
        let mut cmd = Command::new(hbl_bin());
        cmd.args(args);
        self.env(&mut cmd);
        cmd
    }

    /// Runs hbl against this server; (exit code, stdout, stderr).
    fn hbl(&self, args: &[&str]) -> (i32, String, String) {
        let out = self.command(args).output().expect("run hbl");
        (
            out.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }

    fn ok(&self, args: &[&str]) -> String {
        let (code, out, err) = self.hbl(args);
        assert_eq!(code, 0, "hbl {args:?}:\n{out}\n{err}");
        out
    }

    /// Runs Python with `s3` (a boto3 client of this server) and `BUCKET` defined.
    fn boto(&self, body: &str) -> String {
        let verify = match &self.ca {
            Some(ca) => format!("{:?}", ca.to_string_lossy()),
            None => "True".to_string(),
        };
        let script = format!(
            "import boto3, sys\nBUCKET = {BUCKET:?}\ns3 = boto3.client('s3', endpoint_url={:?}, aws_access_key_id='testing', aws_secret_access_key='testing', region_name='us-east-1', verify={verify})\n{body}\n",
            self.endpoint
        );
        python_with(&[], &script, &[])
    }

    /// Every key under `prefix`, sorted, relative to it.
    fn keys(&self, prefix: &str) -> Vec<String> {
        let out = self.boto(&format!(
            "p = {:?}\nfor page in s3.get_paginator('list_objects_v2').paginate(Bucket=BUCKET, Prefix=p):\n    for o in page.get('Contents', []): print(o['Key'][len(p):])",
            format!("{prefix}/")
        ));
        let mut keys: Vec<String> = out.lines().map(str::to_string).collect();
        keys.sort();
        keys
    }

    fn dir(&self, name: &str) -> PathBuf {
        self.tmp.path().join(name)
    }
}

impl Drop for S3Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The record arguments of the tests: a few short Needle Master episodes with 32 px video.
fn record_args<'a>(episodes: &'a str, seed: &'a str, out: &'a str) -> Vec<&'a str> {
    vec![
        "record",
        "--env",
        "needle:two-gates",
        "--policy",
        "random",
        "--episodes",
        episodes,
        "--seed",
        seed,
        "--size",
        "32",
        "--out",
        out,
    ]
}

/// The names in a directory, sorted.
fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Asserts that the episode directories of two datasets hold the same files, byte for byte.
fn assert_same_episodes(a: &Path, b: &Path) {
    let (a, b) = (a.join("episodes"), b.join("episodes"));
    let eps = names(&a);
    assert_eq!(eps, names(&b), "{} vs {}", a.display(), b.display());
    assert!(!eps.is_empty());
    for ep in eps {
        let (da, db) = (a.join(&ep), b.join(&ep));
        let files = names(&da);
        assert_eq!(files, names(&db), "{ep}");
        for f in files {
            assert!(
                std::fs::read(da.join(&f)).unwrap() == std::fs::read(db.join(&f)).unwrap(),
                "{ep}/{f} differs"
            );
        }
    }
}

#[test]
fn a_recording_into_s3_is_the_local_recording_and_every_reader_verb_reads_it() {
    let s3 = S3Server::start();
    let local = s3.dir("local");
    s3.ok(&record_args("4", "5", local.to_str().unwrap()));
    let url = s3.url("runs/a");
    let out = s3.ok(&record_args("4", "5", &url));
    assert!(
        out.contains(&format!("uploaded 4 episodes")) && out.contains(&url),
        "{out}"
    );
    // What boto3 sees: the dataset's layout, one object per file, a claim per id.
    let keys = s3.keys("runs/a");
    assert!(keys.contains(&"manifest.json".to_string()), "{keys:?}");
    for id in 0..4 {
        let ep = format!("ep-{id:012}");
        assert!(keys.contains(&format!("claims/{ep}")), "{keys:?}");
        assert!(
            keys.contains(&format!("episodes/{ep}/commit.json")),
            "{keys:?}"
        );
        assert!(
            keys.contains(&format!("episodes/{ep}/cam-rgb.mp4")),
            "{keys:?}"
        );
    }
    let pulled = s3.dir("pulled");
    let out = s3.ok(&["store", "pull", &url, pulled.to_str().unwrap()]);
    assert!(out.contains("pulled 4 episodes"), "{out}");
    assert_same_episodes(&local, &pulled);
    // Pulling again downloads nothing.
    let out = s3.ok(&["store", "pull", &url, pulled.to_str().unwrap()]);
    assert!(
        out.contains("0 downloaded") && out.contains("4 unchanged"),
        "{out}"
    );

    let info = s3.ok(&["store", "info", &url]);
    assert!(info.contains("episodes     4 ("), "{info}");
    let verify = s3.ok(&["store", "verify", &url]);
    assert!(verify.starts_with("ok: 4 of 4 episodes intact"), "{verify}");
    assert!(verify.contains("0 leftovers"), "{verify}");
    assert!(
        verify.contains("; 0 episodes added to the mirror"),
        "{verify}"
    );
    // Into a cold cache, every episode goes into the mirror from the bytes verify hashed (the
    // pull after it downloads none again), and the mirror is the dataset.
    let cold = s3.dir("cold-cache");
    let verify_cold = || {
        s3.ok(&[
            "store",
            "verify",
            &url,
            "--cache-dir",
            cold.to_str().unwrap(),
        ])
    };
    let verify = verify_cold();
    assert!(verify.starts_with("ok: 4 of 4 episodes intact"), "{verify}");
    assert!(
        verify.contains("; 4 episodes added to the mirror"),
        "{verify}"
    );
    assert_same_episodes(&local, &cold.join("s3").join(BUCKET).join("runs/a"));
    let verify = verify_cold();
    assert!(
        verify.contains("; 0 episodes added to the mirror"),
        "{verify}"
    );
    let stats = s3.ok(&["store", "stats", &url, "--json"]);
    let local_stats = s3.ok(&["store", "stats", local.to_str().unwrap(), "--json"]);
    assert_eq!(stats, local_stats);
    // An explicit --endpoint, without the environment's.
    let mut cmd = s3.command(&["store", "info", &url, "--json", "--endpoint", &s3.endpoint]);
    cmd.env_remove("AWS_ENDPOINT_URL");
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mcap = s3.dir("a.mcap");
    s3.ok(&["export", "--format", "mcap", &url, mcap.to_str().unwrap()]);
    assert!(std::fs::metadata(&mcap).unwrap().len() > 0);

    // Appending records the next ids into the mirror and uploads only them.
    let mut append = record_args("2", "5", &url);
    append.push("--append");
    let out = s3.ok(&append);
    assert!(out.contains("uploaded 2 episodes"), "{out}");
    let verify = s3.ok(&["store", "verify", &url]);
    assert!(verify.starts_with("ok: 6 of 6 episodes intact"), "{verify}");
    // A second recording into the same prefix without --append is refused, nothing changed.
    let (code, _, err) = s3.hbl(&record_args("1", "9", &url));
    assert_eq!(code, 2);
    assert!(
        err.contains("holds a dataset already") && err.contains("--append"),
        "{err}"
    );
    assert_eq!(
        s3.keys("runs/a").len(),
        keys.len() + 2 * 6,
        "two episodes of six objects"
    );
}

#[test]
fn an_upload_killed_midway_leaves_leftovers_that_verify_names_and_a_second_push_finishes() {
    let s3 = S3Server::start();
    let local = s3.dir("local");
    s3.ok(&record_args("8", "3", local.to_str().unwrap()));
    let url = s3.url("killed");
    let mut child = s3
        .command(&["-v", "store", "push", local.to_str().unwrap(), &url])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut uploaded = 0;
    for line in BufReader::new(stderr).lines() {
        if line.unwrap().contains("uploaded episode") {
            uploaded += 1;
            if uploaded == 2 {
                break;
            }
        }
    }
    assert_eq!(uploaded, 2, "the push logs each episode it commits");
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    // A killed upload's debris, as a crash between files would leave it, planted by boto3 too:
    // an episode directory with files and no commit record.
    s3.boto("s3.put_object(Bucket=BUCKET, Key='killed/episodes/ep-000000000042/steps.parquet', Body=b'half')");

    let (code, out, err) = s3.hbl(&["store", "verify", &url]);
    assert_eq!(code, 0, "committed episodes stay intact:\n{out}\n{err}");
    assert!(
        out.contains(&format!(
            "leftover: {url}/episodes/ep-000000000042/steps.parquet"
        )),
        "{out}"
    );
    let committed = s3
        .keys("killed")
        .iter()
        .filter(|k| k.ends_with("/commit.json"))
        .count();
    assert!(
        (2..8).contains(&committed),
        "{committed} committed when killed"
    );
    // Fresh leftovers may be an upload in progress: --clean keeps them for 10 minutes.
    let out = s3.ok(&["store", "verify", &url, "--clean"]);
    assert!(
        out.contains("(0 removed,") && out.contains("younger than 600 s kept)"),
        "{out}"
    );
    let out = s3.ok(&["store", "verify", &url, "--clean", "--min-age-s", "0"]);
    assert!(out.contains(" removed, 0 younger than 0 s kept)"), "{out}");
    assert!(!out.contains("(0 removed"), "{out}");
    let out = s3.ok(&["store", "verify", &url]);
    assert!(out.contains(", 0 leftovers"), "{out}");
    assert!(
        !s3.keys("killed")
            .iter()
            .any(|k| k.contains("ep-000000000042"))
    );

    // The same push again claims its own ids again and finishes.
    let out = s3.ok(&["store", "push", local.to_str().unwrap(), &url]);
    assert!(
        out.contains(&format!("{} there already", committed)),
        "{out}"
    );
    let pulled = s3.dir("pulled");
    s3.ok(&["store", "pull", &url, pulled.to_str().unwrap()]);
    assert_same_episodes(&local, &pulled);
}

#[test]
fn two_writers_racing_for_the_same_ids_never_share_one() {
    let s3 = S3Server::start();
    let url = s3.url("race");
    s3.ok(&record_args("2", "1", &url));
    // Two appends with their own caches: each records ids 2..5 from its own seed, then both
    // upload at once.
    let spawn = |seed: &str, cache: &str| {
        let cache = s3.dir(cache);
        let mut args = record_args("4", seed, &url);
        args.extend(["--append", "--cache-dir", cache.to_str().unwrap()]);
        s3.command(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn("7", "cache-a"), spawn("8", "cache-b"));
    let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    let won: Vec<bool> = [&a, &b].iter().map(|o| o.status.success()).collect();
    assert_eq!(
        won.iter().filter(|w| **w).count(),
        1,
        "exactly one writer wins:\n{}\n{}",
        String::from_utf8_lossy(&a.stderr),
        String::from_utf8_lossy(&b.stderr)
    );
    let (winner, loser) = if won[0] {
        ("cache-a", &b)
    } else {
        ("cache-b", &a)
    };
    let err = String::from_utf8_lossy(&loser.stderr);
    assert!(
        err.contains("was claimed by another writer") && err.contains("--append"),
        "{err}"
    );
    let out = s3.ok(&["store", "verify", &url]);
    assert!(out.starts_with("ok: 6 of 6 episodes intact"), "{out}");
    let pulled = s3.dir("pulled");
    s3.ok(&["store", "pull", &url, pulled.to_str().unwrap()]);
    let winner_mirror = s3.dir(winner).join("s3").join(BUCKET).join("race");
    assert_same_episodes(&winner_mirror, &pulled);
}

#[test]
fn a_damaged_or_missing_object_is_named_by_verify_and_refused_by_readers() {
    let s3 = S3Server::start();
    let url = s3.url("damaged");
    s3.ok(&record_args("3", "2", &url));
    s3.boto(
        "k = 'damaged/episodes/ep-000000000001/steps.parquet'\n\
         b = bytearray(s3.get_object(Bucket=BUCKET, Key=k)['Body'].read()); b[len(b) // 2] ^= 0x10\n\
         s3.put_object(Bucket=BUCKET, Key=k, Body=bytes(b))\n\
         s3.delete_object(Bucket=BUCKET, Key='damaged/episodes/ep-000000000002/cam-rgb.mp4')",
    );
    // The mirror made by the recording still holds good copies: verify re-hashes the objects.
    let (code, out, _) = s3.hbl(&["store", "verify", &url]);
    assert_eq!(code, 1, "{out}");
    assert!(
        out.contains(&format!(
            "damaged: {url}/episodes/ep-000000000001/steps.parquet: SHA-256 differs"
        )),
        "{out}"
    );
    assert!(
        out.contains(&format!(
            "damaged: {url}/episodes/ep-000000000002/cam-rgb.mp4: missing"
        )),
        "{out}"
    );
    assert!(out.contains("FAILED: 1 of 3 episodes intact"), "{out}");
    // A fresh mirror refuses the damaged object, naming it, and keeps nothing of it.
    let fresh = s3.dir("fresh");
    let (code, _, err) = s3.hbl(&["store", "pull", &url, fresh.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(
        err.contains(&format!("{url}/episodes/ep-000000000001/steps.parquet")),
        "{err}"
    );
    assert!(!fresh.join("episodes/ep-000000000001").exists());
}

#[test]
fn hostile_remote_names_and_in_place_verbs_are_refused() {
    let s3 = S3Server::start();
    let url = s3.url("hostile");
    s3.ok(&record_args("1", "2", &url));
    // A commit record naming a file outside its directory.
    s3.boto(
        "import json\n\
         r = json.loads(s3.get_object(Bucket=BUCKET, Key='hostile/episodes/ep-000000000000/commit.json')['Body'].read())\n\
         r['episode_id'] = 7; r['files'][0]['name'] = '../../../escaped'\n\
         s3.put_object(Bucket=BUCKET, Key='hostile/episodes/ep-000000000007/commit.json', Body=json.dumps(r).encode())",
    );
    let dir = s3.dir("pulled");
    let (code, _, err) = s3.hbl(&["store", "pull", &url, dir.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(
        err.contains("ep-000000000007/commit.json") && err.contains("plain file name"),
        "{err}"
    );
    assert!(!s3.tmp.path().join("escaped").exists());

    let (code, _, err) = s3.hbl(&["store", "compact", &url]);
    assert_eq!(code, 2);
    assert!(
        err.contains("changes a dataset in place") && err.contains("hbl store pull"),
        "{err}"
    );
    // reshape pulls first, and the hostile commit record stops it there.
    let (code, _, err) = s3.hbl(&["reshape", &url, "--reward", "v2"]);
    assert_eq!(code, 2);
    assert!(err.contains("ep-000000000007/commit.json"), "{err}");
    assert!(!s3.tmp.path().join("escaped").exists());
    // A push over a prefix holding another dataset, and of a compacted dataset, write nothing.
    let other = s3.dir("other");
    s3.ok(&record_args("1", "3", other.to_str().unwrap()));
    let keys = s3.keys("hostile");
    let (code, _, err) = s3.hbl(&["store", "push", other.to_str().unwrap(), &url]);
    assert_eq!(code, 2);
    assert!(
        err.contains("is not this one (its manifest differs)"),
        "{err}"
    );
    assert_eq!(s3.keys("hostile"), keys);
    s3.ok(&["store", "compact", other.to_str().unwrap()]);
    let (code, _, err) = s3.hbl(&[
        "store",
        "push",
        other.to_str().unwrap(),
        &s3.url("compacted"),
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("episode 0 is compacted"), "{err}");
    assert!(s3.keys("compacted").is_empty());
    // Pulling into a directory that holds another dataset is refused.
    let (code, _, err) = s3.hbl(&["store", "pull", &url, other.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(err.contains("holds another dataset than"), "{err}");
    let (code, _, err) = s3.hbl(&["store", "info", "s3:///nobucket"]);
    assert_eq!(code, 2);
    assert!(err.contains("names no bucket"), "{err}");
    let (code, _, err) = s3.hbl(&["store", "info", "s3://no-such-bucket/x"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("no dataset here") && err.contains("s3://no-such-bucket/x"),
        "{err}"
    );
    let (code, _, err) = s3.hbl(&["store", "info", &s3.url("nothing-here")]);
    assert_eq!(code, 2);
    assert!(
        err.contains("no dataset here") && err.contains("nothing-here"),
        "{err}"
    );
    let (code, _, err) = s3.hbl(&["store", "verify", dir.to_str().unwrap(), "--clean"]);
    assert_eq!(code, 2);
    assert!(err.contains("--clean applies to s3://"), "{err}");
}

/// Files of the mirror's episode directories, by name, with their count.
fn mirrored_files(mirror: &Path) -> std::collections::BTreeMap<String, usize> {
    let mut names = std::collections::BTreeMap::new();
    for ep in std::fs::read_dir(mirror.join("episodes")).unwrap() {
        for f in std::fs::read_dir(ep.unwrap().path()).unwrap() {
            let name = f.unwrap().file_name().to_string_lossy().into_owned();
            *names.entry(name).or_insert(0) += 1;
        }
    }
    names
}

#[test]
fn state_playback_from_s3_fetches_only_the_tables_it_reads_within_the_cache_bound() {
    let s3 = S3Server::start();
    let url = s3.url("lazy");
    let local = s3.dir("local");
    s3.ok(&record_args("3", "4", local.to_str().unwrap()));
    s3.ok(&["store", "push", local.to_str().unwrap(), &url]);
    let cache = s3.dir("reader-cache");
    let mirror = cache.join("s3").join(BUCKET).join("lazy");
    let cache_arg = cache.to_str().unwrap();
    let out = s3.ok(&["store", "info", &url, "--cache-dir", cache_arg]);
    assert!(out.contains("episodes     3 ("), "{out}");
    assert_eq!(
        mirrored_files(&mirror),
        [("commit.json".to_string(), 3)].into(),
        "info reads commit records only"
    );
    // Readers sharing one mirror take turns at its lock instead of failing.
    let readers: Vec<_> = (0..3)
        .map(|_| {
            s3.command(&["store", "stats", &url, "--cache-dir", cache_arg])
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for r in readers {
        let out = r.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let train = |run: &str, extra: &[&str]| {
        let run = s3.dir(run);
        let mut args = vec![
            "replay-train",
            "--alpha",
            "1",
            "--steps",
            "300",
            "--all-episodes",
            "--data",
            &url,
            "--cache-dir",
            cache_arg,
            "--out",
            run.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        s3.ok(&args)
    };
    let out = train("run-1", &[]);
    assert!(out.contains("300 transitions"), "{out}");
    let files = mirrored_files(&mirror);
    assert_eq!(files.get("steps.parquet"), Some(&3), "{files:?}");
    assert_eq!(files.get("reward-v1.parquet"), Some(&3), "{files:?}");
    assert!(
        !files
            .keys()
            .any(|n| n.ends_with(".mp4") || n.starts_with('.')),
        "state playback fetches no video and leaves no partial file: {files:?}"
    );
    // A bound of 0 MiB evicts every episode file before the read; playback fetches again.
    let out = train("run-2", &["--cache-max-mb", "0"]);
    assert!(out.contains("300 transitions"), "{out}");
    assert_eq!(mirrored_files(&mirror).get("steps.parquet"), Some(&3));
    // A damaged object is refused when it is fetched, naming it.
    s3.boto(
        "k = 'lazy/episodes/ep-000000000002/steps.parquet'\n\
         b = bytearray(s3.get_object(Bucket=BUCKET, Key=k)['Body'].read()); b[len(b) // 2] ^= 0x10\n\
         s3.put_object(Bucket=BUCKET, Key=k, Body=bytes(b))",
    );
    let (code, _, err) = s3.hbl(&[
        "replay-train",
        "--alpha",
        "1",
        "--steps",
        "300",
        "--all-episodes",
        "--data",
        &url,
        "--cache-dir",
        cache_arg,
        "--cache-max-mb",
        "0",
        "--out",
        s3.dir("run-3").to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains(&format!("{url}/episodes/ep-000000000002/steps.parquet"))
            && err.contains("SHA-256"),
        "{err}"
    );
}

#[test]
fn shards_recorded_into_s3_merge_from_s3_into_s3_as_the_unsharded_run() {
    let s3 = S3Server::start();
    let local = s3.dir("unsharded");
    s3.ok(&record_args("6", "11", local.to_str().unwrap()));
    let mut shards = Vec::new();
    for k in 0..3 {
        let url = s3.url(&format!("run/shard-{k}"));
        let mut args = record_args("6", "11", &url);
        let shard = format!("{k}/3");
        args.extend(["--shard", shard.as_str()]);
        s3.ok(&args);
        shards.push(url);
    }
    let merged = s3.url("run/merged");
    let mut args = vec!["store", "merge"];
    args.extend(shards.iter().map(String::as_str));
    args.push(&merged);
    let out = s3.ok(&args);
    assert!(
        out.contains("merged 3 datasets: 6 episodes") && out.contains("uploaded 6 episodes"),
        "{out}"
    );
    let pulled = s3.dir("pulled");
    s3.ok(&["store", "pull", &merged, pulled.to_str().unwrap()]);
    assert_same_episodes(&local, &pulled);
    let (code, _, err) = s3.hbl(&args);
    assert_eq!(code, 2);
    assert!(
        err.contains("holds a dataset already") && err.contains("new prefix"),
        "{err}"
    );
}

/// The episodes holding reward version `name`, as `store info --json` counts them.
fn version_episodes(info_json: &str, name: &str) -> Option<u64> {
    let info: serde_json::Value = serde_json::from_str(info_json).unwrap();
    info["reward_versions"]
        .as_array()
        .unwrap()
        .iter()
        .find(|v| v["name"] == name)
        .map(|v| v["episodes"].as_u64().unwrap())
}

#[test]
fn reshape_of_an_s3_dataset_adds_the_version_in_place_and_mirrors_follow() {
    let s3 = S3Server::start();
    let url = s3.url("shaped");
    let local = s3.dir("local");
    s3.ok(&record_args("4", "3", local.to_str().unwrap()));
    s3.ok(&record_args("4", "3", &url));
    // A mirror and a pulled copy made before the reshape.
    let early = s3.dir("early-cache");
    let early_arg = early.to_str().unwrap();
    let info = s3.ok(&["store", "info", &url, "--json", "--cache-dir", early_arg]);
    assert_eq!(version_episodes(&info, "v2"), None, "{info}");
    let stale = s3.dir("stale");
    s3.ok(&["store", "pull", &url, stale.to_str().unwrap()]);

    let out = s3.ok(&["reshape", "--reward", "v2", &url]);
    assert!(out.contains("4 written"), "{out}");
    assert!(
        out.contains("uploaded 4 episodes' new files (4 files,"),
        "{out}"
    );
    let keys = s3.keys("shaped");
    for id in 0..4 {
        let key = format!("episodes/ep-{id:012}/reward-v2.parquet");
        assert!(keys.contains(&key), "{key} not in {keys:?}");
    }
    // The same as reshaping the same recording in a directory, episode for episode.
    s3.ok(&["reshape", "--reward", "v2", local.to_str().unwrap()]);
    let pulled = s3.dir("pulled");
    s3.ok(&["store", "pull", &url, pulled.to_str().unwrap()]);
    assert_same_episodes(&local, &pulled);
    let verify = s3.ok(&["store", "verify", &url]);
    assert!(verify.starts_with("ok: 4 of 4 episodes intact"), "{verify}");
    // The mirror made before reads the new version; reshaping again changes nothing.
    let info = s3.ok(&["store", "info", &url, "--json", "--cache-dir", early_arg]);
    assert_eq!(version_episodes(&info, "v2"), Some(4), "{info}");
    let out = s3.ok(&["reshape", "--reward", "v2", &url]);
    assert!(
        out.contains("0 written") && out.contains("uploaded 0 episodes'"),
        "{out}"
    );
    // --force would replace committed objects: refused before anything is read.
    let (code, _, err) = s3.hbl(&["reshape", "--reward", "v2", "--force", &url]);
    assert_eq!(code, 2);
    assert!(
        err.contains("never overwrites") && err.contains("--name"),
        "{err}"
    );

    // A copy pulled before the reshape is behind the remote: its push writes nothing.
    let before = s3.keys("shaped");
    let (code, _, err) = s3.hbl(&["store", "push", stale.to_str().unwrap(), &url]);
    assert_eq!(code, 2);
    assert!(
        err.contains(
            "reward versions this copy lacks or holds otherwise (v2); hint: pull it again"
        ),
        "{err}"
    );
    assert_eq!(s3.keys("shaped"), before);
    // Pulled again, it downloads the new reward tables only: its files match the new records.
    let out = s3.ok(&["store", "pull", &url, stale.to_str().unwrap()]);
    assert!(out.contains(": 4 downloaded (4 files,"), "{out}");
    assert_same_episodes(&local, &stale);
    // A copy pulled after it, reshaped under another name, pushes the new version over the
    // committed episodes: new files and commit records, the manifest last.
    s3.ok(&[
        "reshape",
        "--reward",
        "v2",
        "--name",
        "v2-again",
        pulled.to_str().unwrap(),
    ]);
    let out = s3.ok(&["store", "push", pulled.to_str().unwrap(), &url]);
    assert!(
        out.contains("0 episodes uploaded, 4 given new files (4 files,"),
        "{out}"
    );
    let info = s3.ok(&["store", "info", &url, "--json", "--cache-dir", early_arg]);
    assert_eq!(version_episodes(&info, "v2-again"), Some(4), "{info}");
    let verify = s3.ok(&["store", "verify", &url]);
    assert!(verify.starts_with("ok: 4 of 4 episodes intact"), "{verify}");

    // An object already where a new file goes (a killed upload's leftover) is never
    // overwritten: that episode is not replaced, and once verify --clean has removed the
    // leftover a second push finishes.
    s3.boto(
        "s3.put_object(Bucket=BUCKET, Key='shaped/episodes/ep-000000000001/reward-v2-third.parquet', Body=b'not ours')",
    );
    s3.ok(&[
        "reshape",
        "--reward",
        "v2",
        "--name",
        "v2-third",
        pulled.to_str().unwrap(),
    ]);
    let (code, _, err) = s3.hbl(&["store", "push", pulled.to_str().unwrap(), &url]);
    assert_eq!(code, 2);
    assert!(
        err.contains("another object is where a new file goes")
            && err.contains("ep-000000000001/reward-v2-third.parquet"),
        "{err}"
    );
    let commit = s3.boto(
        "print(s3.get_object(Bucket=BUCKET, Key='shaped/episodes/ep-000000000001/commit.json')['Body'].read().decode())",
    );
    assert!(!commit.contains("v2-third"), "{commit}");
    s3.ok(&["store", "verify", &url, "--clean", "--min-age-s", "0"]);
    let out = s3.ok(&["store", "push", pulled.to_str().unwrap(), &url]);
    assert!(out.contains("given new files"), "{out}");
    let verify = s3.ok(&["store", "verify", &url]);
    assert!(verify.starts_with("ok: 4 of 4 episodes intact"), "{verify}");
    assert!(verify.contains("0 leftovers"), "{verify}");
}

/// A server whose certificate was issued by a CA of one's own (MinIO or Ceph behind a lab's
/// CA) is reached over HTTPS when `AWS_CA_BUNDLE` names that CA, as the AWS tools do; without it
/// the refusal says what to set, and a bundle that cannot serve is named before any request.
#[test]
fn a_server_with_a_certificate_of_its_own_ca_is_reached_through_aws_ca_bundle() {
    let s3 = S3Server::start_tls();
    assert!(s3.endpoint.starts_with("https://"), "{}", s3.endpoint);
    let url = s3.url("tls");
    let out = s3.ok(&record_args("3", "1", &url));
    assert!(out.contains("uploaded 3 episodes"), "{out}");
    let verify = s3.ok(&["store", "verify", &url]);
    assert!(verify.starts_with("ok: 3 of 3 episodes intact"), "{verify}");
    assert_eq!(
        s3.keys("tls")
            .iter()
            .filter(|k| k.ends_with("commit.json"))
            .count(),
        3
    );

    // Without the bundle the server's certificate is refused, with what to do.
    let fresh_cache = s3.dir("fresh-cache");
    // Both where a request fails under a hint of its own (a pull) and where none is given
    // (a recording's check that the prefix is free).
    let fresh = fresh_cache.to_str().unwrap();
    let other = s3.url("tls-other");
    for args in [
        vec!["store", "info", &url, "--cache-dir", fresh],
        record_args("1", "1", &other),
    ] {
        let err = refused(s3.command(&args).env_remove("AWS_CA_BUNDLE"));
        assert!(
            err.contains("TLS certificate is not trusted")
                && err.contains("AWS_CA_BUNDLE=FILE")
                && !err.contains("credentials come from"),
            "{err}"
        );
    }

    // A bundle that is missing, holds no certificate or a damaged one is named before any
    // request.
    let not_pem = s3.dir("not-pem.txt");
    std::fs::write(&not_pem, "no certificate here\n").unwrap();
    let damaged = s3.dir("damaged.pem");
    std::fs::write(
        &damaged,
        "-----BEGIN CERTIFICATE-----\nnot base64 at all!!\n-----END CERTIFICATE-----\n",
    )
    .unwrap();
    for (bundle, says) in [
        (s3.dir("missing.pem"), "cannot read it"),
        (not_pem, "it holds no PEM certificate"),
        (damaged, "not PEM certificates"),
    ] {
        let err = refused(
            s3.command(&["store", "info", &url])
                .env("AWS_CA_BUNDLE", &bundle),
        );
        assert!(
            err.contains(says)
                && err.contains(bundle.to_str().unwrap())
                && err.contains("hint: AWS_CA_BUNDLE names a PEM file"),
            "{err}"
        );
    }
}

/// Another process holding `lock` (a dataset's `.lock`, as hbl's own writers do: flock) for
/// `seconds`, started and holding it when this returns.
fn hold_lock(lock: &Path, seconds: f64) -> Child {
    let mut child = Command::new(python_bin())
        .args([
            "-c",
            "import fcntl, sys, time\nf = open(sys.argv[1], 'r+')\nfcntl.flock(f, fcntl.LOCK_EX)\nprint('held', flush=True)\ntime.sleep(float(sys.argv[2]))",
            lock.to_str().unwrap(),
            &seconds.to_string(),
        ])
        .stdout(Stdio::piped())
        .spawn()
        .expect("run .venv/bin/python");
    let mut line = String::new();
    BufReader::new(child.stdout.as_mut().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert_eq!(line.trim(), "held");
    child
}

/// A reader finds the mirror in use by another process (a long pull, verify or recording): it
/// waits for it, up to `HBL_MIRROR_WAIT_S` (120 s by default), and past that stops naming the
/// holder and the ways out; a mirror of its own (`--cache-dir`) reads at once.
#[test]
fn a_reader_of_a_mirror_in_use_waits_for_it_then_says_how_to_go_on() {
    let s3 = S3Server::start();
    let url = s3.url("busy");
    s3.ok(&record_args("2", "1", &url));
    let lock = s3
        .tmp
        .path()
        .join(format!("cache/s3/{BUCKET}/busy"))
        .join(".lock");
    assert!(lock.exists(), "{}", lock.display());

    // Released within the wait: the reader waits and reads.
    let mut holder = hold_lock(&lock, 1.5);
    let start = Instant::now();
    let out = s3
        .command(&["store", "info", &url])
        .env("HBL_MIRROR_WAIT_S", "30")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        start.elapsed() >= Duration::from_millis(800),
        "{:?}",
        start.elapsed()
    );
    holder.wait().unwrap();

    // Held past the wait: exit 2, naming the mirror and the ways out.
    let mut holder = hold_lock(&lock, 60.0);
    let err = refused(
        s3.command(&["store", "info", &url])
            .env("HBL_MIRROR_WAIT_S", "1"),
    );
    assert!(
        err.contains("the mirror is in use by another process")
            && err.contains("after 1 s of waiting")
            && err.contains("HBL_MIRROR_WAIT_S")
            && err.contains("--cache-dir DIR")
            && err.contains(lock.parent().unwrap().to_str().unwrap()),
        "{err}"
    );
    let err = refused(
        s3.command(&["store", "info", &url])
            .env("HBL_MIRROR_WAIT_S", "soon"),
    );
    assert!(
        err.contains("HBL_MIRROR_WAIT_S=\"soon\" is not a whole number of seconds"),
        "{err}"
    );
    let own = s3.dir("own-cache");
    let info = s3.ok(&["store", "info", &url, "--cache-dir", own.to_str().unwrap()]);
    assert!(info.contains("needle:two-gates"), "{info}");
    let _ = holder.kill();
    let _ = holder.wait();
}
