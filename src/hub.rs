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

    /// A repo id (dataset, policy, checkpoint, VAE) was found in none of the places searched.
    #[error(
        "{what} {arg:?}: not found; tried {}; {hint}",
        tried.join(", then ")
    )]
    NotFoundIn {
        /// What was looked for (`--dataset`, `model.checkpoint`, ...).
        what: String,
        /// What the user passed.
        arg: String,
        /// Every place searched, in order.
        tried: Vec<String>,
        /// How to fix it.
        hint: String,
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
    /// LeRobot's dataset home (`$HF_LEROBOT_HOME`, else `$HF_HOME/lerobot`): datasets there
    /// are `<home>/<org>/<name>/` (what `lerobot` downloads and records into).
    pub lerobot_home: PathBuf,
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
    /// Read `HF_HUB_CACHE`, `HF_HOME`, `HF_HUB_OFFLINE`, `HF_TOKEN`, `HF_TOKEN_PATH`,
    /// `HF_ENDPOINT` and `HF_LEROBOT_HOME`.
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
        let lerobot_home = env_nonempty("HF_LEROBOT_HOME")
            .map(PathBuf::from)
            .unwrap_or_else(|| hf_home.join("lerobot"));
        Self {
            cache_dir,
            lerobot_home,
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

/// The hub client `opts` describe (cache, token, progress, endpoint).
fn api(opts: &HubOptions) -> Result<hf_hub::api::sync::Api, hf_hub::api::sync::ApiError> {
    let mut builder = ApiBuilder::from_cache(Cache::new(opts.cache_dir.clone()))
        .with_token(opts.token.clone())
        .with_progress(opts.progress);
    if let Some(e) = &opts.endpoint {
        builder = builder.with_endpoint(e.clone());
    }
    builder.build()
}

/// A failed download of `file` from `repo` at `revision` (the HTTP status read from `msg`).
fn download_error(repo: &str, revision: &str, file: &str, msg: String) -> HubError {
    HubError::Download {
        repo: repo.into(),
        revision: revision.into(),
        file: file.into(),
        status: status_of(&msg),
        msg,
    }
}

fn resolve_online(
    repo: &str,
    revision: &str,
    required: &[&str],
    optional: &[&str],
    opts: &HubOptions,
) -> Result<ModelFiles, HubError> {
    let download_err = |file: &str, msg: String| download_error(repo, revision, file, msg);
    let api = api(opts)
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

/// Whether `s` has the shape of a Hugging Face repo id `org/name[@revision]` (not a check that
/// the repo exists). Paths starting with `/`, `./`, `../` or `~` never are.
pub fn looks_like_repo_id(s: &str) -> bool {
    parse_repo_id(s).is_ok()
}

/// What kind of hub repo a snapshot is taken of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RepoKind {
    /// A model repo (`models--org--name` in the cache): checkpoints, VAEs, exported policies.
    Model,
    /// A dataset repo (`datasets--org--name`): LeRobot datasets.
    Dataset,
}

impl RepoKind {
    fn repo_type(self) -> RepoType {
        match self {
            Self::Model => RepoType::Model,
            Self::Dataset => RepoType::Dataset,
        }
    }

    fn cache_prefix(self) -> &'static str {
        match self {
            Self::Model => "models",
            Self::Dataset => "datasets",
        }
    }
}

/// Split `arg` into `(repo, revision)`; an explicit `revision` (`--revision`) wins over `@rev`
/// only when they agree or `@rev` is absent.
fn repo_and_revision(arg: &str, revision: Option<&str>) -> Result<(String, String, bool), String> {
    let (repo, rev) = parse_repo_id(arg)?;
    let explicit_at = arg.contains('@');
    match revision {
        Some(r) if explicit_at && r != rev => Err(format!(
            "revision {rev:?} after '@' disagrees with --revision {r:?}; give one of them"
        )),
        Some(r) => Ok((repo, r.to_string(), true)),
        None => Ok((repo, rev, explicit_at)),
    }
}

/// The snapshot directory of `repo` at `revision` in the hub cache, if there is one: the commit
/// in `refs/<revision>` (a branch or tag), or `revision` itself when it is a cached commit.
pub fn cached_snapshot(
    cache_dir: &Path,
    kind: RepoKind,
    repo: &str,
    revision: &str,
) -> Option<PathBuf> {
    let folder = cache_dir.join(format!(
        "{}--{}",
        kind.cache_prefix(),
        repo.replace('/', "--")
    ));
    let commit = std::fs::read_to_string(folder.join("refs").join(revision))
        .ok()
        .map(|c| c.trim().to_string())
        .unwrap_or_else(|| revision.to_string());
    let snap = folder.join("snapshots").join(commit);
    snap.is_dir().then_some(snap)
}

/// Every file of a hub repo at `revision`, downloaded into (or found in) the cache; returns the
/// snapshot directory. Needs the network (the file list comes from the hub's API).
fn download_snapshot(
    kind: RepoKind,
    repo: &str,
    revision: &str,
    opts: &HubOptions,
) -> Result<PathBuf, HubError> {
    let err = |file: &str, msg: String| download_error(repo, revision, file, msg);
    let api = api(opts).map_err(|e| err("(file list)", e.to_string()))?;
    let api_repo = api.repo(Repo::with_revision(
        repo.to_string(),
        kind.repo_type(),
        revision.to_string(),
    ));
    let info = api_repo
        .info()
        .map_err(|e| err("(file list)", e.to_string()))?;
    let mut snapshot = None;
    for s in &info.siblings {
        let p = api_repo
            .get(&s.rfilename)
            .map_err(|e| err(&s.rfilename, e.to_string()))?;
        if snapshot.is_none() {
            // <snapshot>/<rfilename>: strip the file's own components
            let mut d = p.clone();
            for _ in Path::new(&s.rfilename).components() {
                d.pop();
            }
            snapshot = Some(d);
        }
    }
    snapshot.ok_or_else(|| HubError::NotFoundIn {
        what: "repo".into(),
        arg: format!("{repo}@{revision}"),
        tried: vec![format!(
            "the hub ({})",
            opts.endpoint.as_deref().unwrap_or("https://huggingface.co")
        )],
        hint: "the repo has no files".into(),
    })
}

/// A local directory, or the snapshot of a hub repo (`org/name[@revision]`): an existing
/// directory wins; then the hub cache (`<kind>s--org--name/snapshots/<commit>`), where a
/// snapshot must hold every file of `marker`; then, unless `HF_HUB_OFFLINE`, a download of the
/// whole repo. `what` names the flag or key in errors.
pub fn resolve_repo_dir(
    what: &str,
    arg: &str,
    revision: Option<&str>,
    kind: RepoKind,
    marker: &[&str],
    opts: &HubOptions,
) -> Result<PathBuf, HubError> {
    let path = Path::new(arg);
    if path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let (repo, rev, _) = repo_and_revision(arg, revision).map_err(|why| HubError::NotFound {
        arg: arg.into(),
        why,
    })?;
    let has_marker = |d: &Path| marker.iter().all(|m| d.join(m).is_file());
    let mut tried = vec![format!("a local directory {arg:?}")];
    match cached_snapshot(&opts.cache_dir, kind, &repo, &rev) {
        Some(s) if has_marker(&s) => return Ok(s),
        Some(s) => tried.push(format!("{} (lacks {})", s.display(), marker.join(" + "))),
        None => tried.push(format!(
            "the hub cache {} ({}--{} revision {rev})",
            opts.cache_dir.display(),
            kind.cache_prefix(),
            repo.replace('/', "--")
        )),
    }
    if opts.offline {
        return Err(HubError::NotFoundIn {
            what: what.into(),
            arg: arg.into(),
            tried,
            hint: "HF_HUB_OFFLINE is set: unset it to download, fill the cache (e.g. \
                   `huggingface-cli download`), or pass a local directory"
                .into(),
        });
    }
    let snap = download_snapshot(kind, &repo, &rev, opts)?;
    if !has_marker(&snap) {
        tried.push(format!("the hub: {}", snap.display()));
        return Err(HubError::NotFoundIn {
            what: what.into(),
            arg: arg.into(),
            tried,
            hint: format!("the repo has no {}; check the id", marker.join(" + ")),
        });
    }
    Ok(snap)
}

/// A LeRobot dataset root for `--dataset` / `data.dataset`: an existing directory as given;
/// else a repo id `org/name[@revision]` (or `--revision`) found in LeRobot's home
/// `$HF_LEROBOT_HOME/org/name` (only without an explicit revision: that copy has no revision
/// of record), then in the hub cache's `datasets--org--name` snapshot, then (unless
/// `HF_HUB_OFFLINE`) downloaded. A dataset root holds `meta/info.json`.
pub fn resolve_dataset(
    what: &str,
    arg: &str,
    revision: Option<&str>,
    opts: &HubOptions,
) -> Result<PathBuf, HubError> {
    let path = Path::new(arg);
    if path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let (repo, _, explicit_rev) =
        repo_and_revision(arg, revision).map_err(|why| HubError::NotFound {
            arg: arg.into(),
            why: format!(
                "{why}; a dataset is a LeRobot dataset root (the directory holding \
                 meta/info.json) or a repo id such as lerobot/libero_10"
            ),
        })?;
    let home = opts.lerobot_home.join(&repo);
    if !explicit_rev && home.join("meta/info.json").is_file() {
        return Ok(home);
    }
    resolve_repo_dir(
        what,
        arg,
        revision,
        RepoKind::Dataset,
        &["meta/info.json"],
        opts,
    )
    .map_err(|e| match e {
        HubError::NotFoundIn {
            what,
            arg,
            mut tried,
            hint,
        } => {
            tried.insert(
                1,
                if explicit_rev {
                    format!(
                        "LeRobot's home {} (skipped: a revision was given)",
                        home.display()
                    )
                } else {
                    format!("LeRobot's home {}", home.display())
                },
            );
            HubError::NotFoundIn {
                what,
                arg,
                tried,
                hint,
            }
        }
        o => o,
    })
}

/// One weights file for `model.checkpoint`, `model.vae`, `--vae`: an existing file as given;
/// else `org/name[@revision]` (the first of `names` the repo has) or
/// `org/name[@revision]:path/in/repo` (that file), from the hub cache or downloaded.
pub fn resolve_weights_file(
    what: &str,
    arg: &str,
    names: &[&str],
    opts: &HubOptions,
) -> Result<PathBuf, HubError> {
    let path = Path::new(arg);
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    let (id, file) = match arg.split_once(':') {
        Some((id, f)) if !f.is_empty() => (id, Some(f)),
        _ => (arg, None),
    };
    if !looks_like_repo_id(id) {
        return Err(HubError::NotFound {
            arg: arg.into(),
            why: format!(
                "{what}: no such file, and not a Hugging Face repo id (org/name[@revision] or \
                 org/name[@revision]:file)"
            ),
        });
    }
    let candidates: Vec<&str> = match file {
        Some(f) => vec![f],
        None => names.to_vec(),
    };
    for name in &candidates {
        let files = resolve_model_files_with(id, &[], &[name], opts)?;
        if let Some(p) = files.get(name) {
            return Ok(p.to_path_buf());
        }
    }
    Err(HubError::NotFoundIn {
        what: what.into(),
        arg: arg.into(),
        tried: vec![
            format!("a local file {arg:?}"),
            format!(
                "{} in {id} ({})",
                candidates.join(" / "),
                if opts.offline {
                    format!(
                        "the hub cache {}, HF_HUB_OFFLINE set",
                        opts.cache_dir.display()
                    )
                } else {
                    "the hub cache and the hub".to_string()
                }
            ),
        ],
        hint: "name the file with org/name:path/in/repo, set HF_TOKEN for a gated repo (and \
               accept its licence on huggingface.co), or pass a local file"
            .into(),
    })
}

/// Lexically join `rel` onto `base` and drop `.` / `..` components (`configs/../runs` →
/// `runs`), so paths resolved against a config's directory print as the user thinks of them.
/// An absolute `rel` is returned as is.
pub fn join_clean(base: &Path, rel: &Path) -> PathBuf {
    use std::path::Component;
    if rel.is_absolute() {
        return rel.to_path_buf();
    }
    let mut out = PathBuf::new();
    for c in base.join(rel).components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                let last = out.components().next_back();
                match last {
                    Some(Component::Normal(_)) => {
                        out.pop();
                    }
                    Some(Component::RootDir) | Some(Component::Prefix(_)) => {}
                    _ => out.push(".."),
                }
            }
            o => out.push(o.as_os_str()),
        }
    }
    out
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

    #[test]
    fn clean_joins() {
        let j = |b: &str, r: &str| join_clean(Path::new(b), Path::new(r));
        assert_eq!(j("configs", "../runs/x"), PathBuf::from("runs/x"));
        assert_eq!(j("", "a/./b"), PathBuf::from("a/b"));
        assert_eq!(j("/r/configs", "../../../x"), PathBuf::from("/x"));
        assert_eq!(j("a", "/abs"), PathBuf::from("/abs"));
        assert_eq!(j("", "../x"), PathBuf::from("../x"));
        assert_eq!(j("c", "../../x"), PathBuf::from("../x"));
    }

    #[test]
    fn revisions_agree() {
        assert_eq!(
            repo_and_revision("o/n", Some("v2")).unwrap(),
            ("o/n".into(), "v2".into(), true)
        );
        assert_eq!(
            repo_and_revision("o/n@v2", None).unwrap(),
            ("o/n".into(), "v2".into(), true)
        );
        assert!(repo_and_revision("o/n@v1", Some("v2")).is_err());
    }
}
