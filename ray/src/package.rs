//! A job's files as Ray ships a `working_dir`: one zip uploaded once, named by its content.

use std::io::Write;

use sha2::{Digest, Sha256};

/// A zip of named files, named `_ray_pkg_<hash>.zip` after its bytes (Ray's own naming), so
/// the same files upload once and a changed file is a new package.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Package {
    name: String,
    bytes: Vec<u8>,
}

impl Package {
    /// Zips `files` (name, contents) at the archive's top level, in the given order, stored
    /// uncompressed with fixed timestamps (the same files give the same bytes).
    pub fn zip(files: &[(&str, &[u8])]) -> Package {
        let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .last_modified_time(zip::DateTime::default())
            .unix_permissions(0o644);
        for (name, data) in files {
            w.start_file(*name, opts).expect("writing to memory");
            w.write_all(data).expect("writing to memory");
        }
        let bytes = w.finish().expect("writing to memory").into_inner();
        let hash = hex::encode(&Sha256::digest(&bytes)[..16]);
        Package { name: format!("_ray_pkg_{hash}.zip"), bytes }
    }

    /// `_ray_pkg_<hash>.zip`.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The zip.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }

    /// Its URI in the cluster's store, for `runtime_env.working_dir`.
    pub fn uri(&self) -> String {
        format!("gcs://{}", self.name)
    }
}
