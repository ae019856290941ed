//! A real crash test: a child process writing episodes is killed with SIGKILL at random
//! moments; the dataset must then open, verify, and hold exactly the committed episodes.
//!
//! The child is this test binary itself, re-run on the ignored test `crash_child_writes_forever`
//! with `HBL_CRASH_DIR` set; it prints `committed ID` after every commit returns.

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use hbl::store::video::CodecProfile;
use hbl::store::{Dataset, DatasetWriter, StoreError, verify};
use rand::{Rng, SeedableRng};

use crate::common::*;

#[test]
#[ignore = "run only as the child of kill9_at_random_points_loses_only_the_episode_in_flight"]
fn crash_child_writes_forever() {
    let Ok(dir) = std::env::var("HBL_CRASH_DIR") else {
        return;
    };
    let dir = std::path::PathBuf::from(dir);
    let w = if dir.join("manifest.json").exists() {
        DatasetWriter::open(&dir).expect("open")
    } else {
        create(&dir, vec![rgb_camera(CodecProfile::h264())])
    };
    println!("ready");
    for i in 0.. {
        let rec = write_episode(&w, None, 5 + (i % 7), i % 2 == 0);
        println!("committed {}", rec.episode_id);
    }
}

#[test]
fn kill9_at_random_points_loses_only_the_episode_in_flight() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2026);
    let mut committed: BTreeSet<u64> = BTreeSet::new();
    for round in 0..6 {
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "store_crash::crash_child_writes_forever",
                "--ignored",
                "--nocapture",
                "--test-threads",
                "1",
            ])
            .env("HBL_CRASH_DIR", &dir)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawn the writer child");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel::<String>();
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        // Wait until the child holds the dataset, then check that a second writer is refused.
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let line = rx
                .recv_timeout(Duration::from_secs(60))
                .expect("child output");
            // libtest prints the test's name on the same line before the test's own output.
            if line.ends_with("ready") {
                break;
            }
            assert!(Instant::now() < deadline);
        }
        match DatasetWriter::open(&dir) {
            Err(StoreError::Locked { .. }) => {}
            other => panic!(
                "a second process must be refused while the child writes, got {:?}",
                other.map(|_| ())
            ),
        }
        // Let it commit a random number of episodes, then kill it at a random moment.
        let wait_commits = rng.random_range(1..6);
        let mut seen_in_round = 0;
        while seen_in_round < wait_commits {
            let line = rx
                .recv_timeout(Duration::from_secs(60))
                .expect("child commits");
            if let Some(id) = committed_id(&line) {
                committed.insert(id);
                seen_in_round += 1;
            }
        }
        std::thread::sleep(Duration::from_micros(rng.random_range(0..40_000)));
        child.kill().expect("SIGKILL");
        child.wait().unwrap();
        reader.join().unwrap();
        while let Ok(line) = rx.try_recv() {
            if let Some(id) = committed_id(&line) {
                committed.insert(id);
            }
        }
        let ds = Dataset::open(&dir).expect("the dataset opens after SIGKILL");
        let on_disk: BTreeSet<u64> = ds.episodes().iter().map(|e| e.episode_id).collect();
        // Every reported commit is there; at most one more (committed but not yet printed).
        assert!(
            committed.is_subset(&on_disk),
            "round {round}: lost committed episodes"
        );
        let extra: Vec<_> = on_disk.difference(&committed).collect();
        assert!(
            extra.len() <= 1,
            "round {round}: unexpected episodes {extra:?}"
        );
        committed = on_disk;
        let report = verify(&dir).unwrap();
        assert!(report.is_ok(), "round {round}: {:?}", report.problems);
        for e in ds.episodes() {
            ds.read_step_columns(e.episode_id)
                .expect("every committed episode reads");
        }
    }
    // A new writer clears the staging debris and continues with fresh ids.
    let w = DatasetWriter::open(&dir).unwrap();
    assert_eq!(std::fs::read_dir(dir.join(".staging")).unwrap().count(), 0);
    let rec = write_episode(&w, None, 3, true);
    assert!(rec.episode_id > *committed.iter().next_back().unwrap());
    drop(w);
    assert!(verify(&dir).unwrap().is_ok());
}

fn committed_id(line: &str) -> Option<u64> {
    let at = line.find("committed ")?;
    line[at + "committed ".len()..].trim().parse().ok()
}
