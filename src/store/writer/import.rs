//! Copying committed episodes of another dataset into this one (`merge`, `store filter`):
//! `DatasetWriter::import_from`, `import_episode`, with the commit protocol of a fresh episode
//! and every file checked against its SHA-256.

use std::fs;
use std::path::Path;
use std::sync::atomic::Ordering;

use super::{DatasetWriter, lock};
use crate::store::error::{Result, StoreError};
use crate::store::manifest::{
    self, COMMIT_FILE, CommitRecord, FileEntry, LOOSE_FORMAT_VERSION, STAGING_DIR,
};
use crate::store::reader::Dataset;
use crate::store::tables;

impl DatasetWriter {
    /// Copies episode `id` of dataset `src` into this one under the same id (see
    /// `import_episode`). A compacted episode becomes a loose one: its rows are read from the
    /// shard (checked) and written as the episode's own tables.
    pub fn import_from(&self, src: &Dataset, id: u64) -> Result<()> {
        let record = src.episode(id)?;
        if record.compacted.is_none() {
            return self.import_episode(&src.episode_dir(id), record);
        }
        let m = src.manifest();
        let mut files: Vec<(String, Vec<u8>)> = Vec::new();
        let path = src.episode_dir(id).join(manifest::steps_file());
        files.push((
            manifest::steps_file().to_string(),
            tables::encode_steps(&m.env, &src.read_step_columns(id)?)
                .map_err(|e| StoreError::parquet(&path, e))?,
        ));
        for v in record.returns.keys() {
            let rewards = src.read_rewards(id, v)?;
            let sha = m
                .reward_versions
                .iter()
                .find(|r| &r.name == v)
                .map_or(String::new(), |r| r.params_sha256.clone());
            let name = manifest::reward_file(v);
            files.push((
                name.clone(),
                tables::encode_rewards(id, &rewards, v, &sha)
                    .map_err(|e| StoreError::parquet(src.episode_dir(id).join(&name), e))?,
            ));
        }
        for c in &m.cameras {
            let name = manifest::frame_index_file(&c.spec.name);
            files.push((
                name.clone(),
                tables::encode_frame_index(&src.frame_index(id, &c.spec.name)?)
                    .map_err(|e| StoreError::parquet(src.episode_dir(id).join(&name), e))?,
            ));
        }
        let mut loose = record.clone();
        loose.format_version = LOOSE_FORMAT_VERSION;
        loose.compacted = None;
        loose.files.retain(|f| !manifest::is_table_file(&f.name));
        for (name, bytes) in &files {
            loose.files.push(FileEntry::of_bytes(name, bytes));
        }
        loose.files.sort_by(|a, b| a.name.cmp(&b.name));
        self.import_with(&src.episode_dir(id), &loose, &files)
    }

    /// Copies a committed episode of another dataset into this one under the same id, with the
    /// same commit protocol as a fresh episode (staging, fsync, rename). Every file is checked
    /// against its SHA-256 while it is copied.
    pub fn import_episode(&self, src_episode_dir: &Path, record: &CommitRecord) -> Result<()> {
        if record.compacted.is_some() {
            return Err(StoreError::BadEpisode {
                episode: record.episode_id,
                message: "is compacted: its tables are in a shard; import it with import_from"
                    .into(),
            });
        }
        self.import_with(src_episode_dir, record, &[])
    }

    /// `import_episode`, with some of the record's files given in memory instead of copied.
    fn import_with(
        &self,
        src_episode_dir: &Path,
        record: &CommitRecord,
        given: &[(String, Vec<u8>)],
    ) -> Result<()> {
        let id = record.episode_id;
        {
            let mut ids = lock(&self.ids);
            let shard = lock(&self.manifest).shard;
            if !shard.owns(id) {
                return Err(StoreError::BadEpisode {
                    episode: id,
                    message: format!(
                        "id does not belong to shard {}/{}",
                        shard.index, shard.count
                    ),
                });
            }
            if ids.used.contains(&id) || ids.in_flight.contains(&id) {
                return Err(StoreError::BadEpisode {
                    episode: id,
                    message: "id is already taken in the output".into(),
                });
            }
            ids.in_flight.insert(id);
        }
        let n = self.staging_counter.fetch_add(1, Ordering::Relaxed);
        let staging = self.dir.join(STAGING_DIR).join(format!(
            "{}-{}-{n}",
            manifest::episode_dir_name(id),
            std::process::id()
        ));
        let result = (|| {
            fs::create_dir_all(&staging)
                .map_err(|e| StoreError::io("creating a staging directory", &staging, e))?;
            for entry in &record.files {
                if let Some((_, bytes)) = given.iter().find(|(n, _)| *n == entry.name) {
                    manifest::write_synced(&staging.join(&entry.name), bytes)?;
                    continue;
                }
                let src = src_episode_dir.join(&entry.name);
                let bytes = manifest::read_checked(&src, entry)?;
                manifest::write_synced(&staging.join(&entry.name), &bytes)?;
            }
            let json = serde_json::to_vec_pretty(record).map_err(|e| StoreError::BadManifest {
                path: staging.join(COMMIT_FILE),
                message: e.to_string(),
            })?;
            manifest::write_synced(&staging.join(COMMIT_FILE), &json)?;
            manifest::sync_dir(&staging)?;
            // Before the episode is visible: an older hbl must not meet its tables unwarned.
            self.require_format_version(record.format_version)?;
            let episodes = manifest::episodes_dir(&self.dir);
            let target = episodes.join(manifest::episode_dir_name(id));
            fs::rename(&staging, &target)
                .map_err(|e| StoreError::io("committing an episode", &target, e))?;
            manifest::sync_dir(&episodes)
        })();
        let mut ids = lock(&self.ids);
        ids.in_flight.remove(&id);
        match result {
            Ok(()) => {
                ids.used.insert(id);
                Ok(())
            }
            Err(e) => {
                let _ = fs::remove_dir_all(&staging);
                Err(e)
            }
        }
    }
}
