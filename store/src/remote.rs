//! Object storage for what has to outlive one machine — the policy registry, datasets and run
//! artifacts — at a URL, through the `object_store` crate: `s3://bucket/prefix`,
//! `gs://bucket/prefix`, `az://container/prefix`, `file:///dir` or `memory://`. Credentials
//! and endpoints come from the providers' usual variables (`AWS_*`, `GOOGLE_*`, `AZURE_*`;
//! e.g. `AWS_ENDPOINT_URL` and `AWS_ALLOW_HTTP=true` for an S3-compatible server).
//!
//! A local directory stays the working copy (a dataset's crash-safe appends need a file
//! system's rename); the remote copy is pushed and pulled whole, and each format's commit
//! object travels so that a reader never sees half of what a writer put there:
//! - a dataset's catalog (`meta/episodes/…`) is pushed after every other file and pulled before
//!   them: data files only grow at their end, so a reader holding an older catalog and newer
//!   data sees exactly the older catalog's episodes, never an episode that is not whole;
//! - a policy version's `policy.json` is pushed after its `policy.onnx` and a version exists
//!   for readers only once it is there (the local registry's rule too).
//!
//! Every object is written by one `PUT` (atomic in every store `object_store` speaks to).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use object_store::path::Path as Key;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};

use crate::StoreError;

/// The file that commits a policy version.
pub const POLICY_COMMIT: &str = "policy.json";

/// A store at a URL and the prefix under it.
#[derive(Clone, Debug)]
pub struct Remote {
    store: Arc<dyn ObjectStore>,
    root: Key,
    url: String,
}

fn remote_err(url: &str, e: impl std::fmt::Display) -> StoreError {
    StoreError::Remote(format!("{url}: {e}"))
}

fn io(path: &Path, source: std::io::Error) -> StoreError {
    StoreError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Is `rel` (a path relative to what is pushed) part of a dataset's catalog, the commit?
fn is_catalog(rel: &str) -> bool {
    rel.starts_with("meta/episodes/") || rel.contains("/meta/episodes/")
}

impl Remote {
    /// The store a URL names, configured from the environment's provider variables.
    pub fn open(url: &str) -> Result<Self, StoreError> {
        let options = std::env::vars().filter(|(k, _)| {
            ["AWS_", "GOOGLE_", "AZURE_"]
                .iter()
                .any(|p| k.starts_with(p))
        });
        Self::open_with(url, options)
    }

    /// The store a URL names, configured by `options` (the providers' variable names, e.g.
    /// `AWS_ENDPOINT_URL`, or object_store's keys, e.g. `aws_allow_http`).
    pub fn open_with(
        url: &str,
        options: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, StoreError> {
        let parsed = url::Url::parse(url).map_err(|e| {
            StoreError::Invalid(format!(
                "{url:?} is not a store URL (s3://, gs://, az://, file://, memory://): {e}"
            ))
        })?;
        let (store, root) =
            object_store::parse_url_opts(&parsed, options).map_err(|e| remote_err(url, e))?;
        Ok(Self {
            store: Arc::from(store),
            root,
            url: url.trim_end_matches('/').to_string(),
        })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    fn key(&self, rel: &str) -> Key {
        rel.split('/')
            .filter(|p| !p.is_empty())
            .fold(self.root.clone(), |k, part| k.join(part))
    }

    /// Uploads one file to `rel`.
    pub async fn put_file(&self, file: &Path, rel: &str) -> Result<(), StoreError> {
        let bytes = tokio::fs::read(file).await.map_err(|e| io(file, e))?;
        self.store
            .put(&self.key(rel), PutPayload::from(bytes))
            .await
            .map_err(|e| remote_err(&self.url, format!("put {rel}: {e}")))?;
        Ok(())
    }

    /// Downloads `rel` into `file` (a temporary name first, then renamed: a local reader never
    /// sees half a file). `Ok(false)` when the store has no such object.
    pub async fn get_file(&self, rel: &str, file: &Path) -> Result<bool, StoreError> {
        let got = match self.store.get(&self.key(rel)).await {
            Ok(g) => g,
            Err(object_store::Error::NotFound { .. }) => return Ok(false),
            Err(e) => return Err(remote_err(&self.url, format!("get {rel}: {e}"))),
        };
        let bytes = got
            .bytes()
            .await
            .map_err(|e| remote_err(&self.url, format!("get {rel}: {e}")))?;
        if let Some(dir) = file.parent() {
            tokio::fs::create_dir_all(dir)
                .await
                .map_err(|e| io(dir, e))?;
        }
        let mut tmp = file.as_os_str().to_owned();
        tmp.push(".part");
        let tmp = PathBuf::from(tmp);
        tokio::fs::write(&tmp, &bytes)
            .await
            .map_err(|e| io(&tmp, e))?;
        tokio::fs::rename(&tmp, file)
            .await
            .map_err(|e| io(file, e))?;
        Ok(true)
    }

    /// Removes the object at `rel`; one that is not there is no error.
    pub async fn delete(&self, rel: &str) -> Result<(), StoreError> {
        match self.store.delete(&self.key(rel)).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(remote_err(&self.url, format!("delete {rel}: {e}"))),
        }
    }

    /// The names directly under `rel` (its "directories").
    pub async fn children(&self, rel: &str) -> Result<Vec<String>, StoreError> {
        let prefix = self.key(rel);
        let listed = self
            .store
            .list_with_delimiter(Some(&prefix))
            .await
            .map_err(|e| remote_err(&self.url, format!("list {rel}: {e}")))?;
        let mut names: Vec<String> = listed
            .common_prefixes
            .iter()
            .filter_map(|p| p.filename().map(str::to_string))
            .collect();
        names.sort();
        Ok(names)
    }

    /// Every object under `rel`, as paths relative to it.
    async fn objects(&self, rel: &str) -> Result<Vec<String>, StoreError> {
        use futures_util::TryStreamExt;
        let prefix = self.key(rel);
        let metas: Vec<object_store::ObjectMeta> = self
            .store
            .list(Some(&prefix))
            .try_collect()
            .await
            .map_err(|e| remote_err(&self.url, format!("list {rel}: {e}")))?;
        let mut out: Vec<String> = metas
            .iter()
            .filter_map(|m| {
                let parts: Vec<_> = m.location.prefix_match(&prefix)?.collect();
                Some(
                    parts
                        .iter()
                        .map(|p| p.as_ref())
                        .collect::<Vec<_>>()
                        .join("/"),
                )
            })
            .collect();
        out.sort();
        Ok(out)
    }

    /// Uploads every file under `dir` to `rel/…`, each dataset's catalog after every other
    /// file (its commit). Temporary files (`*.tmp`, `*.part`) and lock files stay local.
    pub async fn push_dir(&self, dir: &Path, rel: &str) -> Result<usize, StoreError> {
        let mut files = Vec::new();
        walk(dir, dir, &mut files)?;
        files.retain(|(_, r)| {
            !(r.ends_with(".tmp") || r.ends_with(".part") || r.ends_with("/.lock") || r == ".lock")
        });
        // Data before catalogs: a stable sort on "is it a catalog".
        files.sort_by_key(|(_, r)| (is_catalog(r), r.clone()));
        for (path, r) in &files {
            self.put_file(path, &format!("{rel}/{r}")).await?;
        }
        Ok(files.len())
    }

    /// Downloads `rel/…` into `dir`, each dataset's catalog before every other file (so that
    /// the catalog read never names rows the data read lacks). The number of files.
    pub async fn pull_dir(&self, rel: &str, dir: &Path) -> Result<usize, StoreError> {
        let mut objects = self.objects(rel).await?;
        objects.sort_by_key(|r| (!is_catalog(r), r.clone()));
        for r in &objects {
            self.get_file(&format!("{rel}/{r}"), &dir.join(r)).await?;
        }
        Ok(objects.len())
    }

    /// Publishes one version of a policy from the local registry `policies`
    /// (`<name>/<version>/`): its files, then `policy.json`, which commits it.
    pub async fn push_policy(
        &self,
        policies: &Path,
        name: &str,
        version: u32,
    ) -> Result<(), StoreError> {
        let dir = policies.join(name).join(version.to_string());
        let mut files = Vec::new();
        walk(&dir, &dir, &mut files)?;
        if !files.iter().any(|(_, r)| r == POLICY_COMMIT) {
            return Err(StoreError::Invalid(format!(
                "{}: no {POLICY_COMMIT}, not a policy version",
                dir.display()
            )));
        }
        files.sort_by_key(|(_, r)| (r == POLICY_COMMIT, r.clone()));
        for (path, r) in &files {
            self.put_file(path, &format!("policies/{name}/{version}/{r}"))
                .await?;
        }
        Ok(())
    }

    /// The committed versions of a policy in the store, oldest first.
    pub async fn policy_versions(&self, name: &str) -> Result<Vec<u32>, StoreError> {
        let mut versions = Vec::new();
        for v in self.children(&format!("policies/{name}")).await? {
            let Ok(n) = v.parse::<u32>() else { continue };
            let commit = self.key(&format!("policies/{name}/{v}/{POLICY_COMMIT}"));
            match self.store.head(&commit).await {
                Ok(_) => versions.push(n),
                Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(remote_err(&self.url, e)),
            }
        }
        versions.sort_unstable();
        Ok(versions)
    }

    /// The names of the policies the store holds.
    pub async fn policy_names(&self) -> Result<Vec<String>, StoreError> {
        self.children("policies").await
    }

    /// Brings every committed version of `name` the local registry lacks into it, each
    /// version's `policy.json` last (so the local scan sees it only whole). The versions
    /// fetched.
    pub async fn pull_policy(&self, policies: &Path, name: &str) -> Result<Vec<u32>, StoreError> {
        let mut fetched = Vec::new();
        for v in self.policy_versions(name).await? {
            let dir = policies.join(name).join(v.to_string());
            if dir.join(POLICY_COMMIT).is_file() {
                continue;
            }
            let rel = format!("policies/{name}/{v}");
            let mut objects = self.objects(&rel).await?;
            objects.sort_by_key(|r| (r == POLICY_COMMIT, r.clone()));
            for r in &objects {
                self.get_file(&format!("{rel}/{r}"), &dir.join(r)).await?;
            }
            fetched.push(v);
        }
        Ok(fetched)
    }
}

/// The committed versions of every policy in a local registry (`<name>/<version>/policy.json`),
/// by name, oldest first.
pub fn local_policy_versions(policies: &Path) -> Vec<(String, Vec<u32>)> {
    let mut out = Vec::new();
    let Ok(names) = std::fs::read_dir(policies) else {
        return out;
    };
    for name in names.flatten() {
        let Ok(versions) = std::fs::read_dir(name.path()) else {
            continue;
        };
        let mut vs: Vec<u32> = versions
            .flatten()
            .filter(|v| v.path().join(POLICY_COMMIT).is_file())
            .filter_map(|v| v.file_name().to_str()?.parse().ok())
            .collect();
        if !vs.is_empty() {
            vs.sort_unstable();
            out.push((name.file_name().to_string_lossy().into_owned(), vs));
        }
    }
    out.sort();
    out
}

/// Every file under `dir`, with its path relative to `root` ('/'-separated).
fn walk(root: &Path, dir: &Path, out: &mut Vec<(PathBuf, String)>) -> Result<(), StoreError> {
    let entries = std::fs::read_dir(dir).map_err(|e| io(dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| io(dir, e))?;
        let path = entry.path();
        let kind = entry.file_type().map_err(|e| io(&path, e))?;
        if kind.is_dir() {
            walk(root, &path, out)?;
        } else if kind.is_file() {
            let rel = path
                .strip_prefix(root)
                .expect("walked under its root")
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect::<Vec<_>>()
                .join("/");
            out.push((path, rel));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn local(name: &str) -> (PathBuf, Remote) {
        let dir = std::env::temp_dir().join(format!("miles-remote-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("store")).unwrap();
        let url = format!("file://{}", dir.join("store").display());
        (dir, Remote::open(&url).unwrap())
    }

    #[tokio::test]
    async fn a_policy_version_exists_once_its_manifest_is_there() {
        let (dir, remote) = local("policy");
        let reg = dir.join("reg");
        std::fs::create_dir_all(reg.join("p/1")).unwrap();
        std::fs::write(reg.join("p/1/policy.onnx"), b"onnx").unwrap();
        assert!(
            remote.push_policy(&reg, "p", 1).await.is_err(),
            "no manifest"
        );
        // Half a publication: the weights without the manifest.
        remote
            .put_file(&reg.join("p/1/policy.onnx"), "policies/p/1/policy.onnx")
            .await
            .unwrap();
        assert!(remote.policy_versions("p").await.unwrap().is_empty());
        std::fs::write(reg.join("p/1/policy.json"), b"{}").unwrap();
        remote.push_policy(&reg, "p", 1).await.unwrap();
        assert_eq!(remote.policy_versions("p").await.unwrap(), [1]);
        assert_eq!(remote.policy_names().await.unwrap(), ["p"]);
        let there = dir.join("there");
        assert_eq!(remote.pull_policy(&there, "p").await.unwrap(), [1]);
        assert_eq!(
            std::fs::read(there.join("p/1/policy.onnx")).unwrap(),
            b"onnx"
        );
        assert!(remote.pull_policy(&there, "p").await.unwrap().is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// An S3 endpoint over TLS that does not answer: an error naming the store, not a panic
    /// (with two rustls providers compiled into the workspace, one has to be chosen).
    #[tokio::test]
    async fn an_unreachable_store_is_an_error_not_a_panic() {
        let opts = [
            ("AWS_ENDPOINT_URL", "https://127.0.0.1:9"),
            ("AWS_ACCESS_KEY_ID", "x"),
            ("AWS_SECRET_ACCESS_KEY", "x"),
            ("AWS_REGION", "us-east-1"),
            ("AWS_MAX_RETRIES", "0"),
            ("AWS_RETRY_TIMEOUT", "1s"),
        ];
        let remote = Remote::open_with(
            "s3://bucket/p",
            opts.map(|(k, v)| (k.to_string(), v.to_string())),
        )
        .unwrap();
        let e = remote.policy_names().await.unwrap_err().to_string();
        assert!(e.contains("s3://bucket/p"), "{e}");
    }

    #[test]
    fn bad_urls_are_refused_with_what_is_accepted() {
        let e = Remote::open("not a url").unwrap_err().to_string();
        assert!(e.contains("s3://"), "{e}");
    }
}
