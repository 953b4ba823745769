//! Faults around `finetune`, `export` and `predict` (issue 11, probes 1–3 and 7), each run on
//! the binary with a deadline (a hang fails the test instead of stalling CI): zero steps to run,
//! damaged `last` checkpoints, a diverging learning rate, resuming with another config,
//! non-finite weights given to export / predict, an export mixing a baseline's weights with
//! robust_wam.json, and a bad `data.image_size`. Each asserts the exit code, that the message
//! names the file or key and the fix, and that nothing the user had was changed.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;

use candle_core::{Device, Tensor};

/// Seconds any one command may take before it counts as a hang (a tiny run takes a few).
const DEADLINE: u64 = 300;

fn sets(run: &Path, extra: &[&str]) -> Vec<String> {
    let mut s = vec![
        "robust.ablation=baseline".to_string(),
        format!("train.output_dir={}", run.display()),
        "train.steps=2".into(),
        "train.log_every=1".into(),
        "train.save_every=1".into(),
    ];
    s.extend(extra.iter().map(|x| x.to_string()));
    s
}

/// A tiny baseline `finetune` into `run` (2 steps, a checkpoint each), with more `--set`s and
/// arguments.
fn finetune(run: &Path, more_sets: &[&str], args: &[&str]) -> Output {
    common::output_within(
        &mut common::finetune_tiny_cmd(&sets(run, more_sets), args),
        DEADLINE,
    )
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

fn code(o: &Output) -> i32 {
    o.status.code().expect("exited, not killed")
}

/// Every file under `dir` (symlinks as their target) → its bytes: to assert nothing changed.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, d: &Path, out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            let rel = p.strip_prefix(root).unwrap().to_path_buf();
            let meta = std::fs::symlink_metadata(&p).unwrap();
            if meta.file_type().is_symlink() {
                let t = std::fs::read_link(&p).unwrap();
                out.insert(rel, t.to_string_lossy().as_bytes().to_vec());
            } else if meta.is_dir() {
                walk(root, &p, out);
            } else {
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// Rewrite a safetensors file with every float tensor mapped by `f`.
fn rewrite(path: &Path, f: impl Fn(&str, &Tensor) -> Tensor) {
    let m = candle_core::safetensors::load(path, &Device::Cpu).unwrap();
    let m: std::collections::HashMap<String, Tensor> = m
        .into_iter()
        .map(|(k, t)| {
            let t = if t.dtype().is_float() { f(&k, &t) } else { t };
            (k, t)
        })
        .collect();
    candle_core::safetensors::save(&m, path).unwrap();
}

/// A finished 2-step baseline run in `tmp/name`.
fn finished_run(tmp: &Path, name: &str) -> PathBuf {
    let run = tmp.join(name);
    let o = finetune(&run, &[], &[]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    run
}

#[test]
fn zero_steps_left_and_resume_config_changes() {
    let tmp = tempfile::tempdir().unwrap();
    let run = finished_run(tmp.path(), "run");
    let before = snapshot(&run);

    // resume of a finished run: a message and exit 0 (was: hung forever)
    let o = finetune(&run, &[], &["--resume"]);
    let e = stderr(&o);
    assert_eq!(code(&o), 0, "{e}");
    assert!(
        e.contains("nothing to do") && e.contains("at step 2") && e.contains("train.steps"),
        "{e}"
    );
    // --stop-after below the current step (was: hung forever)
    let o = finetune(&run, &[], &["--resume", "--stop-after", "1"]);
    let e = stderr(&o);
    assert_eq!(code(&o), 0, "{e}");
    assert!(
        e.contains("nothing to do") && e.contains("--stop-after 1 is reached"),
        "{e}"
    );
    assert_eq!(snapshot(&run), before, "a run with nothing to do changed");
    // --stop-after 0: a usage error, nothing created (was: hung forever)
    let fresh = tmp.path().join("fresh");
    let o = finetune(&fresh, &[], &["--stop-after", "0"]);
    let e = stderr(&o);
    assert_eq!(code(&o), 2, "{e}");
    assert!(e.contains("--stop-after") && e.contains("0"), "{e}");
    assert!(!fresh.exists());

    // another config: every key that changes the math is listed, nothing is written
    let o = finetune(
        &run,
        &[
            "optim.lr=1e-3",
            "train.batch_size=1",
            "train.grad_accum=2",
            "train.seed=5",
        ],
        &["--resume"],
    );
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    for k in [
        "cannot resume",
        "config.yaml",
        "optim.lr: run 0.0001, now 0.001",
        "train.batch_size: run 2, now 1",
        "train.grad_accum: run 1, now 2",
        "train.seed: run 0, now 5",
        "--config",
    ] {
        assert!(e.contains(k), "`{k}` missing:\n{e}");
    }
    assert_eq!(snapshot(&run), before, "a refused resume changed the run");
    // the safe keys need the flag; then the run continues on the longer schedule
    let o = finetune(&run, &["train.steps=3"], &["--resume"]);
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("train.steps: run 2, now 3 (allowed with --allow-config-change train.steps)"),
        "{e}"
    );
    assert_eq!(snapshot(&run), before);
    let o = finetune(
        &run,
        &["train.steps=3", "optim.lr=1e-3"],
        &["--resume", "--allow-config-change", "train.steps"],
    );
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("optim.lr") && !e.contains("train.steps: run"),
        "{e}"
    );
    let o = finetune(
        &run,
        &["train.steps=3"],
        &["--resume", "--allow-config-change", "optim.lr"],
    );
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(e.contains("--allow-config-change optim.lr: only"), "{e}");
    assert_eq!(snapshot(&run), before);
    let o = finetune(
        &run,
        &["train.steps=3"],
        &["--resume", "--allow-config-change", "train.steps"],
    );
    let e = stderr(&o);
    assert_eq!(code(&o), 0, "{e}");
    assert!(e.contains("train.steps changes from 2 to 3"), "{e}");
    let cfg = std::fs::read_to_string(run.join("config.yaml")).unwrap();
    assert!(cfg.contains("steps: 3"), "{cfg}");
    assert!(run.join("checkpoints/000003/model.safetensors").is_file());
}

#[test]
fn damaged_last_checkpoints_are_named_and_never_hang() {
    let tmp = tempfile::tempdir().unwrap();
    let base = finished_run(tmp.path(), "base");
    type Damage = fn(&Path);
    let cases: [(&str, Damage, &[&str]); 6] = [
        (
            "truncated weights",
            |ck| {
                let p = ck.join("model.safetensors");
                let b = std::fs::read(&p).unwrap();
                std::fs::write(&p, &b[..b.len() / 2]).unwrap();
            },
            &["000002/model.safetensors"],
        ),
        (
            "garbage state.json",
            |ck| std::fs::write(ck.join("training_state/state.json"), b"{\"step\": ").unwrap(),
            &["state.json", "earlier checkpoint"],
        ),
        (
            "no optimiser state",
            |ck| std::fs::remove_file(ck.join("training_state/optimizer.safetensors")).unwrap(),
            &["optimizer.safetensors"],
        ),
        (
            "last points at a removed checkpoint",
            |ck| std::fs::remove_dir_all(ck).unwrap(),
            &["points at 000002", "ln -sfn 000001"],
        ),
        (
            "non-finite weights (a diverged run of an older version)",
            |ck| {
                rewrite(&ck.join("model.safetensors"), |_, t| {
                    (t * f64::INFINITY).unwrap()
                })
            },
            &["hold NaN or infinite values", "earlier checkpoint"],
        ),
        (
            "weights of another model",
            |ck| {
                let p = ck.join("model.safetensors");
                let m = candle_core::safetensors::load(&p, &Device::Cpu).unwrap();
                let (k, _) = m.iter().next().unwrap();
                let mut m = m.clone();
                let k = k.clone();
                m.insert(
                    k,
                    Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
                );
                candle_core::safetensors::save(&m, &p).unwrap();
            },
            &["000002", "the model has"],
        ),
    ];
    for (i, (what, damage, want)) in cases.iter().enumerate() {
        let run = tmp.path().join(format!("case{i}"));
        common::copy_dir(&base, &run).unwrap();
        // copy_dir copies `last` as a directory; make it the symlink again
        std::fs::remove_dir_all(run.join("checkpoints/last")).unwrap();
        std::os::unix::fs::symlink("000002", run.join("checkpoints/last")).unwrap();
        damage(&run.join("checkpoints/000002"));
        let before = snapshot(&run);
        let t = std::time::Instant::now();
        // the run is complete at step 2: ask for more steps so the resume has work to do
        let o = finetune(
            &run,
            &["train.steps=4"],
            &["--resume", "--allow-config-change", "train.steps"],
        );
        let e = stderr(&o);
        assert_eq!(code(&o), 1, "{what}: {e}");
        for w in *want {
            assert!(e.contains(w), "{what}: `{w}` missing in\n{e}");
        }
        assert_eq!(snapshot(&run), before, "{what}: the run changed");
        eprintln!("{what}: refused in {:.1} s", t.elapsed().as_secs_f64());
    }
}

#[test]
fn a_diverging_lr_saves_nothing_and_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let o = finetune(&run, &["optim.lr=1e300"], &[]);
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("the update of step 1 made")
            && e.contains("non-finite")
            && e.contains("no checkpoint was saved yet")
            && e.contains("optim.lr")
            && !e.contains("intact"),
        "{e}"
    );
    assert!(!run.join("checkpoints/last").exists());
    let saved: Vec<_> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .collect();
    assert!(saved.is_empty(), "{saved:?}");
}

#[test]
fn export_and_predict_refuse_non_finite_weights_and_mixed_exports() {
    let tmp = tempfile::tempdir().unwrap();
    let run = finished_run(tmp.path(), "run");
    // a diverged checkpoint (as an older version saved it): export refuses, writes nothing
    let bad = tmp.path().join("bad");
    common::copy_dir(&run, &bad).unwrap();
    let ck = bad.join("checkpoints/000002");
    rewrite(&ck.join("model.safetensors"), |k, t| {
        if k.contains("blocks.0") {
            (t * f64::NAN).unwrap()
        } else {
            t.clone()
        }
    });
    let out = tmp.path().join("exp_bad");
    let o = common::output_within(
        common::bin()
            .args(["export", "--checkpoint"])
            .arg(&ck)
            .arg("--out")
            .arg(&out),
        DEADLINE,
    );
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("model.safetensors")
            && e.contains("hold NaN or infinite values")
            && e.contains("earlier checkpoint")
            && e.contains("Nothing was written"),
        "{e}"
    );
    assert!(!out.exists());
    assert!(!tmp.path().join(".exp_bad.partial").exists());

    // a good export, then its weights poisoned: predict refuses at load
    let exp = tmp.path().join("exp");
    let o = common::output_within(
        common::bin()
            .args(["export", "--checkpoint"])
            .arg(run.join("checkpoints/last"))
            .arg("--out")
            .arg(&exp),
        DEADLINE,
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(!tmp.path().join(".exp.partial").exists());
    let predict = |dir: &Path| {
        common::output_within(
            common::bin()
                .args(["predict", "--checkpoint"])
                .arg(dir)
                .args(["--dataset", "tests/fixtures/datasets/mw-v30-image"])
                .args(["--episode", "0", "--frame", "3"]),
            DEADLINE,
        )
    };
    let o = predict(&exp);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let nan = tmp.path().join("exp_nan");
    common::copy_dir(&exp, &nan).unwrap();
    rewrite(&nan.join("model.safetensors"), |_, t| {
        (t * f64::NAN).unwrap()
    });
    let o = predict(&nan);
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("exp_nan/model.safetensors") && e.contains("hold NaN or infinite values"),
        "{e}"
    );
    // finite but huge weights: the sampler overflows; the actions are refused, not printed
    let huge = tmp.path().join("exp_huge");
    common::copy_dir(&exp, &huge).unwrap();
    rewrite(&huge.join("model.safetensors"), |_, t| (t * 1e30).unwrap());
    let o = predict(&huge);
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("non-finite values in its [8 x 4] action chunk"),
        "{e}"
    );
    assert!(!String::from_utf8_lossy(&o.stdout).contains("NaN"));

    // a baseline's weights beside a robust_wam.json: refused, not served as 0 queries
    let mixed = tmp.path().join("exp_mixed");
    common::copy_dir(&exp, &mixed).unwrap();
    std::fs::write(
        mixed.join("robust_wam.json"),
        r#"{"K": 8, "positions": [1, 3, 5, 7, 1, 3, 5, 7]}"#,
    )
    .unwrap();
    let o = predict(&mixed);
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("robust_wam.json")
            && e.contains("holds no `robust_wam.queries`")
            && e.contains("export the run again"),
        "{e}"
    );
}

#[test]
fn image_size_that_the_model_cannot_take_is_refused_before_anything() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let o = finetune(&run, &["data.image_size=[48, 48]"], &[]);
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("data.image_size") && e.contains("multiples of 32") && e.contains("[64, 48]"),
        "{e}"
    );
    assert!(!run.exists());
}

/// A start refused late (after the run directory was opened: the VAE or the base checkpoint
/// cannot be read) leaves no run directory behind, so the corrected rerun needs no
/// `--overwrite`; with `--overwrite` over a finished run the old run is left intact.
#[test]
fn a_start_refused_late_leaves_nothing_behind_and_loses_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    for bad in [
        "model.vae=/nonexistent/vae.safetensors",
        "model.checkpoint=/nonexistent/wam.safetensors",
    ] {
        let o = finetune(&run, &[bad], &[]);
        let e = stderr(&o);
        assert_eq!(code(&o), 1, "{e}");
        let key = bad.split('=').next().unwrap();
        assert!(e.contains(key) && e.contains("/nonexistent/"), "{e}");
        assert!(
            !run.exists(),
            "{bad}: a refused start left {}",
            run.display()
        );
    }
    let done = finished_run(tmp.path(), "done");
    let before = snapshot(&done);
    let o = finetune(
        &done,
        &["model.vae=/nonexistent/vae.safetensors"],
        &["--overwrite"],
    );
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    assert_eq!(
        snapshot(&done),
        before,
        "--overwrite refused late changed the old run"
    );
}

/// Copy the parquet file `src` to `dst` column by column (values and levels as read), with
/// An in-place edit of one column's values.
type Edit<'a, V> = dyn Fn(&mut Vec<V>) + 'a;

/// `edit` applied to the f32 values of the column whose path starts with `column`.
fn rewrite_parquet(src: &Path, dst: &Path, column: &str, edit: impl Fn(&mut Vec<f32>)) {
    use parquet::column::reader::get_typed_column_reader;
    use parquet::data_type::*;
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::file::writer::{SerializedFileWriter, SerializedRowGroupWriter};
    use std::sync::Arc;

    fn copy<T: DataType>(
        rg: &dyn parquet::file::reader::RowGroupReader,
        i: usize,
        w: &mut SerializedRowGroupWriter<'_, std::fs::File>,
        edit: Option<&Edit<'_, T::T>>,
    ) {
        let d = rg.metadata().column(i).column_descr_ptr();
        let mut r = get_typed_column_reader::<T>(rg.get_column_reader(i).unwrap());
        let (mut def, mut rep, mut vals) = (vec![], vec![], vec![]);
        loop {
            let (n, _, _) = r
                .read_records(1 << 20, Some(&mut def), Some(&mut rep), &mut vals)
                .unwrap();
            if n == 0 {
                break;
            }
        }
        if let Some(edit) = edit {
            edit(&mut vals);
        }
        let mut c = w.next_column().unwrap().unwrap();
        c.typed::<T>()
            .write_batch(
                &vals,
                (d.max_def_level() > 0).then_some(&def[..]),
                (d.max_rep_level() > 0).then_some(&rep[..]),
            )
            .unwrap();
        c.close().unwrap();
    }

    let reader = SerializedFileReader::new(std::fs::File::open(src).unwrap()).unwrap();
    let schema = reader
        .metadata()
        .file_metadata()
        .schema_descr()
        .root_schema_ptr();
    let mut w = SerializedFileWriter::new(
        std::fs::File::create(dst).unwrap(),
        schema,
        Arc::new(parquet::file::properties::WriterProperties::builder().build()),
    )
    .unwrap();
    for g in 0..reader.num_row_groups() {
        let rg = reader.get_row_group(g).unwrap();
        let mut rw = w.next_row_group().unwrap();
        for i in 0..rg.num_columns() {
            let d = rg.metadata().column(i).column_descr_ptr();
            let hit = d.path().string().starts_with(column);
            use parquet::basic::Type as P;
            match d.physical_type() {
                P::BOOLEAN => copy::<BoolType>(&*rg, i, &mut rw, None),
                P::INT32 => copy::<Int32Type>(&*rg, i, &mut rw, None),
                P::INT64 => copy::<Int64Type>(&*rg, i, &mut rw, None),
                P::FLOAT if hit => copy::<FloatType>(&*rg, i, &mut rw, Some(&edit)),
                P::FLOAT => copy::<FloatType>(&*rg, i, &mut rw, None),
                P::DOUBLE => copy::<DoubleType>(&*rg, i, &mut rw, None),
                P::BYTE_ARRAY => copy::<ByteArrayType>(&*rg, i, &mut rw, None),
                P::FIXED_LEN_BYTE_ARRAY => copy::<FixedLenByteArrayType>(&*rg, i, &mut rw, None),
                t => panic!("column type {t:?}"),
            }
        }
        rw.close().unwrap();
    }
    w.close().unwrap();
}

#[test]
fn a_nan_action_in_the_dataset_is_refused_at_start() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    let fixture = common::fixture_dir("datasets/mw-v30-image");
    common::copy_dir(&fixture, &ds).unwrap();
    let lengths: Vec<usize> = robust_wam::data::LeRobotDataset::open(&fixture)
        .unwrap()
        .episodes()
        .iter()
        .map(|e| e.length)
        .collect();
    let row = lengths[0] + lengths[1] + 5; // episode 2, frame 5
    let data = ds.join("data/chunk-000/file-000.parquet");
    rewrite_parquet(
        &fixture.join("data/chunk-000/file-000.parquet"),
        &data,
        "action",
        // called once per row group, in order: find the value's place in this one
        {
            let seen = std::cell::Cell::new(0usize);
            move |v: &mut Vec<f32>| {
                let (start, at) = (seen.get(), row * 4 + 1);
                if (start..start + v.len()).contains(&at) {
                    v[at - start] = f32::NAN;
                }
                seen.set(start + v.len());
            }
        },
    );
    let before = snapshot(&ds);
    let run = tmp.path().join("run");
    let o = finetune(&run, &[&format!("data.dataset={}", ds.display())], &[]);
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("file-000.parquet")
            && e.contains("episode 2 frame 5 column `action`[1] is NaN")
            && e.contains("fix or drop the episode"),
        "{e}"
    );
    assert!(!run.join("policy.json").exists() && !run.join("config.yaml").exists());
    assert_eq!(snapshot(&ds), before);
    // the same run starts once the data is fixed, without --overwrite
    std::fs::copy(fixture.join("data/chunk-000/file-000.parquet"), &data).unwrap();
    let o = finetune(
        &run,
        &[&format!("data.dataset={}", ds.display()), "train.steps=1"],
        &[],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
}

/// Targets of another teacher of the same width (tiny_a with one weight changed): refused at
/// start when the config pins the teacher, and on resume of a run that recorded it.
#[test]
fn targets_of_another_teacher_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ta = tmp.path().join("targets_a");
    common::extract_tiny_targets(&ta);
    let teacher_b = tmp.path().join("teacher_b");
    std::fs::create_dir_all(&teacher_b).unwrap();
    let tiny_a = common::fixture_dir("dinov3/tiny_a");
    std::fs::copy(tiny_a.join("config.json"), teacher_b.join("config.json")).unwrap();
    std::fs::copy(
        tiny_a.join("model.safetensors"),
        teacher_b.join("model.safetensors"),
    )
    .unwrap();
    let first = std::cell::Cell::new(true);
    rewrite(&teacher_b.join("model.safetensors"), |_, t| {
        if first.replace(false) {
            (t + 1e-3).unwrap()
        } else {
            t.clone()
        }
    });
    let tb = tmp.path().join("targets_b");
    let o = common::output_within(
        common::bin()
            .args([
                "extract-targets",
                "--dataset",
                "tests/fixtures/datasets/mw-v30-image",
                "--progress",
                "none",
                "--teacher",
            ])
            .arg(&teacher_b)
            .arg("--out")
            .arg(&tb),
        DEADLINE,
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let sha = |t: &Path| -> String {
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(t.join("manifest.json")).unwrap())
                .unwrap();
        m["teacher"]["weights_sha256"].as_str().unwrap().to_string()
    };
    let (sa, sb) = (sha(&ta), sha(&tb));
    assert_ne!(sa, sb);
    let run = tmp.path().join("run");
    let robust = |targets: &Path, more: &[&str], args: &[&str]| {
        let mut s = vec![
            format!("data.targets={}", targets.display()),
            format!("train.output_dir={}", run.display()),
            "train.steps=2".to_string(),
            "train.save_every=1".into(),
        ];
        s.extend(more.iter().map(|x| x.to_string()));
        common::output_within(&mut common::finetune_tiny_cmd(&s, args), DEADLINE)
    };
    // pinned teacher, other targets: refused at start, before the run dir exists
    let o = robust(&tb, &[&format!("data.teacher_sha256={sa}")], &[]);
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("data.teacher_sha256")
            && e.contains(&sb)
            && e.contains("re-run extract-targets"),
        "{e}"
    );
    assert!(!run.exists());
    // unpinned: the run records its teacher; resuming with the other teacher's targets is refused
    let o = robust(&ta, &[], &["--stop-after", "1"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let cfg = std::fs::read_to_string(run.join("config.yaml")).unwrap();
    assert!(cfg.contains("teacher_sha256") && cfg.contains(&sa), "{cfg}");
    let before = snapshot(&run);
    let o = robust(&tb, &[], &["--resume"]);
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains(&format!("data.teacher_sha256: run \"{sa}\", now \"{sb}\""))
            && e.contains("data.targets: run"),
        "{e}"
    );
    assert_eq!(snapshot(&run), before);
}

/// A full disk (simulated for one file: its temporary name is a symlink to /dev/full): the
/// error names the file; the run is left resumable.
#[test]
fn a_write_error_names_the_file() {
    if !Path::new("/dev/full").exists() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let o = finetune(&run, &[], &["--stop-after", "1"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let planted = run.join(".model_config.yaml.partial");
    std::os::unix::fs::symlink("/dev/full", &planted).unwrap();
    let o = finetune(&run, &[], &["--resume"]);
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(
        e.contains("model_config.yaml") && e.contains("No space left on device"),
        "{e}"
    );
    assert!(std::fs::symlink_metadata(&planted).is_err(), "temp left");
    let o = finetune(&run, &[], &["--resume"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
}
