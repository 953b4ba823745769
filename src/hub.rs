//! Where weights come from: a local directory, a Hugging Face repo id, or the offline cache.
//!
//! [`resolve_model_files`] takes what the user typed (`ID|DIR`) and a list of required and
//! optional file names, and returns local paths for them:
//!
//! - an existing directory is used as is (a local directory wins over a repo id of the same
//!   name); every required file must be in it;
//! - anything else that looks like a repo id (`org/name`, optionally `org/name@revision`) goes
//!   through the `hf-hub` crate: files already in the cache are used without network, missing
//!   ones are downloaded. The cache is `$HF_HUB_CACHE`, else `$HF_HOME/hub`, else
//!   `~/.cache/huggingface/hub` (the layout Python's `huggingface_hub` uses, so both share it).
//!   The token is `$HF_TOKEN`, else the file `$HF_TOKEN_PATH`, else `$HF_HOME/token`
//!   (`huggingface-cli login` writes it);
//! - with `HF_HUB_OFFLINE=1` only the cache is consulted, and a file that is not there is an
//!   error that names it.
//!
//! The module knows nothing about DINOv3: the umT5 and FastWAM loaders use it too.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hf_hub::api::sync::ApiBuilder;
use hf_hub::{Cache, Repo, RepoType};

/// The DINOv3 teacher used when none is given.
pub const DEFAULT_TEACHER_ID: &str = "facebook/dinov3-vitb16-pretrain-lvd1689m";

/// Failure to find model files. Every message says what to do about it.
#[derive(Debug, thiserror::Error)]
pub enum HubError {
    /// A local directory lacks required files.
    #[error(
        "model directory {dir} lacks {}; a model directory must hold {} (as written by \
         save_pretrained), or pass a Hugging Face repo id instead",
        missing.join(", "), required.join(" + ")
    )]
    MissingLocalFiles {
        /// The directory.
        dir: PathBuf,
        /// Required files not in it.
        missing: Vec<String>,
        /// Everything required.
        required: Vec<String>,
    },

    /// The argument is neither an existing directory nor a valid repo id.
    #[error(
        "{arg:?} is not an existing directory and not a Hugging Face repo id (org/name[@revision]): \
         {why}; pass a local model directory or a repo id such as {DEFAULT_TEACHER_ID}"
    )]
    NotFound {
        /// What the user passed.
        arg: String,
        /// Why it was rejected.
        why: String,
    },

    /// `HF_HUB_OFFLINE` is set and the cache lacks a required file.
    #[error(
        "HF_HUB_OFFLINE is set and {file} of {repo} (revision {revision}) is not in the cache {cache}; \
         unset HF_HUB_OFFLINE to download it, or pass a local model directory"
    )]
    NotInCache {
        /// Repo id.
        repo: String,
        /// Revision (branch, tag or commit).
        revision: String,
        /// The missing file.
        file: String,
        /// The cache directory searched.
        cache: PathBuf,
    },

    /// Downloading a file failed.
    #[error(
        "cannot download {file} from {repo} (revision {revision}): {msg}{hint}",
        hint = download_hint(*status)
    )]
    Download {
        /// Repo id.
        repo: String,
        /// Revision.
        revision: String,
        /// The file.
        file: String,
        /// HTTP status when the server answered.
        status: Option<u16>,
        /// The underlying error text.
        msg: String,
    },
}

fn download_hint(status: Option<u16>) -> &'static str {
    match status {
        Some(401) | Some(403) => {
            "; the repo is gated, private or does not exist: check the id, accept its licence \
             on huggingface.co with your account, then set HF_TOKEN (or run `huggingface-cli \
             login`), or pass a local model directory"
        }
        Some(404) => "; check the repo id and revision, or pass a local model directory",
        _ => {
            "; check the network, set HF_TOKEN for gated repos (and accept the licence on \
             huggingface.co), use HF_HUB_OFFLINE=1 with a filled cache, or pass a local model \
             directory"
        }
    }
}

/// Where the resolved files came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelSource {
    /// A local directory.
    LocalDir(PathBuf),
    /// The Hugging Face hub (possibly only its local cache).
    Hub {
        /// Repo id, `org/name`.
        repo: String,
        /// Revision asked for (`main` unless `@rev` was given).
        revision: String,
        /// Whether only the cache was consulted (`HF_HUB_OFFLINE`).
        offline: bool,
    },
}

/// Local paths of a model's files.
#[derive(Debug, Clone)]
pub struct ModelFiles {
    /// The directory path or repo id, as resolved (repo ids without `@revision`).
    pub id: String,
    /// Where the files came from.
    pub source: ModelSource,
    /// File name -> local path, for every required file and every optional file that exists.
    pub files: BTreeMap<String, PathBuf>,
}

impl ModelFiles {
    /// Local path of `name` if it was found (always true for required files).
    pub fn get(&self, name: &str) -> Option<&Path> {
        self.files.get(name).map(PathBuf::as_path)
    }
}

/// Settings that decide how repo ids are resolved; [`HubOptions::from_env`] reads them from
/// the environment like Python's `huggingface_hub`.
#[derive(Debug, Clone)]
pub struct HubOptions {
    /// The hub cache directory (holds `models--org--name/`).
    pub cache_dir: PathBuf,
    /// Only use the cache, never the network.
    pub offline: bool,
    /// Bearer token for gated/private repos.
    pub token: Option<String>,
    /// Hub endpoint (`HF_ENDPOINT`), default `https://huggingface.co`.
    pub endpoint: Option<String>,
    /// Show download progress bars.
    pub progress: bool,
}

fn env_nonempty(key: &str) -> Option<String> {
    std::env::var(key).ok().filter(|v| !v.trim().is_empty())
}

fn env_truthy(key: &str) -> bool {
    env_nonempty(key)
        .map(|v| {
            matches!(
                v.trim().to_ascii_lowercase().as_str(),
                "1" | "true" | "yes" | "on"
            )
        })
        .unwrap_or(false)
}

impl HubOptions {
    /// Read `HF_HUB_CACHE`, `HF_HOME`, `HF_HUB_OFFLINE`, `HF_TOKEN`, `HF_TOKEN_PATH` and
    /// `HF_ENDPOINT`.
    pub fn from_env() -> Self {
        let hf_home = env_nonempty("HF_HOME")
            .map(PathBuf::from)
            .unwrap_or_else(|| {
                // Cache::default() is ~/.cache/huggingface/hub; its parent is the HF home.
                let mut p = Cache::default().path().clone();
                p.pop();
                p
            });
        let cache_dir = env_nonempty("HF_HUB_CACHE")
            .map(PathBuf::from)
            .unwrap_or_else(|| hf_home.join("hub"));
        let token_file = env_nonempty("HF_TOKEN_PATH")
            .map(PathBuf::from)
            .unwrap_or_else(|| hf_home.join("token"));
        let token = env_nonempty("HF_TOKEN")
            .map(|t| t.trim().to_string())
            .or_else(|| {
                std::fs::read_to_string(token_file)
                    .ok()
                    .map(|t| t.trim().to_string())
                    .filter(|t| !t.is_empty())
            });
        Self {
            cache_dir,
            offline: env_truthy("HF_HUB_OFFLINE"),
            token,
            endpoint: env_nonempty("HF_ENDPOINT"),
            progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
        }
    }
}

/// Resolve `id_or_dir` to local files, reading hub settings from the environment
/// ([`HubOptions::from_env`]). Every name in `required` must exist; names in `optional` are
/// returned when present.
pub fn resolve_model_files(
    id_or_dir: &str,
    required: &[&str],
    optional: &[&str],
) -> Result<ModelFiles, HubError> {
    resolve_model_files_with(id_or_dir, required, optional, &HubOptions::from_env())
}

/// [`resolve_model_files`] with explicit settings (tests use this to avoid touching the
/// process environment).
pub fn resolve_model_files_with(
    id_or_dir: &str,
    required: &[&str],
    optional: &[&str],
    opts: &HubOptions,
) -> Result<ModelFiles, HubError> {
    let path = Path::new(id_or_dir);
    if path.is_dir() {
        return resolve_local(path, required, optional);
    }
    if path.exists() {
        return Err(HubError::NotFound {
            arg: id_or_dir.into(),
            why: "it is a file; pass the directory that holds it".into(),
        });
    }
    let (repo, revision) = parse_repo_id(id_or_dir).map_err(|why| HubError::NotFound {
        arg: id_or_dir.into(),
        why,
    })?;
    if opts.offline {
        resolve_offline(&repo, &revision, required, optional, opts)
    } else {
        resolve_online(&repo, &revision, required, optional, opts)
    }
}

fn resolve_local(dir: &Path, required: &[&str], optional: &[&str]) -> Result<ModelFiles, HubError> {
    let missing: Vec<String> = required
        .iter()
        .filter(|f| !dir.join(f).is_file())
        .map(|f| f.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(HubError::MissingLocalFiles {
            dir: dir.to_path_buf(),
            missing,
            required: required.iter().map(|s| s.to_string()).collect(),
        });
    }
    let files = required
        .iter()
        .chain(optional)
        .map(|f| (f.to_string(), dir.join(f)))
        .filter(|(_, p)| p.is_file())
        .collect();
    Ok(ModelFiles {
        id: dir.display().to_string(),
        source: ModelSource::LocalDir(dir.to_path_buf()),
        files,
    })
}

/// Split `org/name[@revision]` and check it is a plausible repo id (so that a mistyped local
/// path is reported as such and does not turn into a network request).
fn parse_repo_id(s: &str) -> Result<(String, String), String> {
    let (repo, revision) = match s.split_once('@') {
        Some((r, rev)) if !rev.is_empty() => (r, rev),
        Some(_) => return Err("empty revision after '@'".into()),
        None => (s, "main"),
    };
    let parts: Vec<&str> = repo.split('/').collect();
    let ok_part = |p: &str| {
        !p.is_empty()
            && !p.starts_with('.')
            && p.chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
    };
    if s.starts_with('/') || s.starts_with("./") || s.starts_with("../") || s.starts_with('~') {
        return Err("no such directory".into());
    }
    if parts.len() != 2 || !parts.iter().all(|p| ok_part(p)) {
        return Err("no such directory, and a repo id must be org/name with only letters, digits, '-', '_' and '.'".into());
    }
    Ok((repo.to_string(), revision.to_string()))
}

fn hub_repo(repo: &str, revision: &str) -> Repo {
    Repo::with_revision(repo.to_string(), RepoType::Model, revision.to_string())
}

/// Look a file up in the cache. Handles both a branch/tag (`refs/<rev>` holds the commit) and
/// a full commit hash given as the revision.
fn cache_lookup(cache_dir: &Path, repo: &str, revision: &str, file: &str) -> Option<PathBuf> {
    let cache = Cache::new(cache_dir.to_path_buf());
    if let Some(p) = cache.repo(hub_repo(repo, revision)).get(file) {
        return Some(p);
    }
    let folder = format!("models--{}", repo.replace('/', "--"));
    let p = cache_dir
        .join(folder)
        .join("snapshots")
        .join(revision)
        .join(file);
    p.is_file().then_some(p)
}

fn resolve_offline(
    repo: &str,
    revision: &str,
    required: &[&str],
    optional: &[&str],
    opts: &HubOptions,
) -> Result<ModelFiles, HubError> {
    let mut files = BTreeMap::new();
    for f in required {
        let p = cache_lookup(&opts.cache_dir, repo, revision, f).ok_or_else(|| {
            HubError::NotInCache {
                repo: repo.into(),
                revision: revision.into(),
                file: f.to_string(),
                cache: opts.cache_dir.clone(),
            }
        })?;
        files.insert(f.to_string(), p);
    }
    for f in optional {
        if let Some(p) = cache_lookup(&opts.cache_dir, repo, revision, f) {
            files.insert(f.to_string(), p);
        }
    }
    Ok(ModelFiles {
        id: repo.into(),
        source: ModelSource::Hub {
            repo: repo.into(),
            revision: revision.into(),
            offline: true,
        },
        files,
    })
}

/// HTTP status in a hf-hub/ureq error message (`...: status code 404`).
fn status_of(msg: &str) -> Option<u16> {
    let i = msg.find("status code ")?;
    msg[i + "status code ".len()..]
        .chars()
        .take_while(char::is_ascii_digit)
        .collect::<String>()
        .parse()
        .ok()
}

fn resolve_online(
    repo: &str,
    revision: &str,
    required: &[&str],
    optional: &[&str],
    opts: &HubOptions,
) -> Result<ModelFiles, HubError> {
    let download_err = |file: &str, msg: String| HubError::Download {
        repo: repo.into(),
        revision: revision.into(),
        file: file.into(),
        status: status_of(&msg),
        msg,
    };
    let mut builder = ApiBuilder::from_cache(Cache::new(opts.cache_dir.clone()))
        .with_token(opts.token.clone())
        .with_progress(opts.progress);
    if let Some(e) = &opts.endpoint {
        builder = builder.with_endpoint(e.clone());
    }
    let api = builder
        .build()
        .map_err(|e| download_err(required.first().copied().unwrap_or(""), e.to_string()))?;
    let api_repo = api.repo(hub_repo(repo, revision));
    let mut files = BTreeMap::new();
    for f in required {
        let p = api_repo
            .get(f)
            .map_err(|e| download_err(f, e.to_string()))?;
        files.insert(f.to_string(), p);
    }
    for f in optional {
        match api_repo.get(f) {
            Ok(p) => {
                files.insert(f.to_string(), p);
            }
            Err(e) => {
                let msg = e.to_string();
                if status_of(&msg) != Some(404) {
                    return Err(download_err(f, msg));
                }
            }
        }
    }
    Ok(ModelFiles {
        id: repo.into(),
        source: ModelSource::Hub {
            repo: repo.into(),
            revision: revision.into(),
            offline: false,
        },
        files,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repo_ids() {
        assert_eq!(
            parse_repo_id("facebook/dinov3-vitb16-pretrain-lvd1689m").unwrap(),
            (
                "facebook/dinov3-vitb16-pretrain-lvd1689m".into(),
                "main".into()
            )
        );
        assert_eq!(
            parse_repo_id("org/name@v1.0").unwrap(),
            ("org/name".into(), "v1.0".into())
        );
        for bad in [
            "/abs/path",
            "./rel",
            "a/b/c",
            "name",
            "org/",
            "org/na me",
            "~/x",
            "o/n@",
        ] {
            assert!(parse_repo_id(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn http_status() {
        assert_eq!(
            status_of("request error: https://huggingface.co/x: status code 403"),
            Some(403)
        );
        assert_eq!(status_of("io error"), None);
        assert!(download_hint(Some(401)).contains("HF_TOKEN"));
    }
}
