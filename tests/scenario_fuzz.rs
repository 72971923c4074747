//! Fuzz-style end to end: mutations of the shipped scenarios, each run by the real
//! `coordinator simulate`, must either finish with finite costs or be refused with a
//! short error that names the offending field — never panic, hang, or write outside
//! the run's folder.
//!
//! The mutations are enumerated systematically over each scenario's TOML value tree
//! (every key deleted; every value given the wrong type, extreme and non-finite
//! numbers, odd array shapes, deep nesting; unknown keys added; path-like names),
//! plus seeded random combinations of them. Each run works on a copy of the scenario
//! cut to a few steps, in a fresh working folder, with `--out` inside it or, for one
//! group, without `--out` (the default `runs/<name>-...`).
//!
//! It prints how many mutations were tried, accepted and refused (`cargo test --test
//! scenario_fuzz -- --nocapture` shows it when the test passes).

use coverage_e2e::{bin, read_json, run_with_deadline};
use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use toml::{Table, Value};

/// Steps of every mutated run: short, but long enough for a kill and a restart.
const STEPS: i64 = 4;
/// A run that takes longer than this is taken as hung.
const DEADLINE: Duration = Duration::from_secs(60);
/// How many seeded random combinations of mutations are tried.
const COMBINATIONS: usize = 300;
/// A refusal's stderr stays within this (no echo of the input).
const MAX_ERROR_LINES: usize = 3;
const MAX_ERROR_BYTES: usize = 1000;
/// The scenario file's name in each working folder (its stem names the scenario when
/// `name` is deleted).
const FILE: &str = "fuzzed.toml";

/// One step of a path into the value tree.
#[derive(Clone, Debug, PartialEq)]
enum Seg {
    Key(String),
    Index(usize),
}

type TreePath = Vec<Seg>;

/// The path as the scenario errors print it: `faults.kill[0].step`.
fn dotted(path: &[Seg]) -> String {
    let mut s = String::new();
    for seg in path {
        match seg {
            Seg::Key(k) if s.is_empty() => s.push_str(k),
            Seg::Key(k) => write!(s, ".{k}").unwrap(),
            Seg::Index(i) => write!(s, "[{i}]").unwrap(),
        }
    }
    s
}

/// Reads a dotted path back (`a.b[2][0].c`); `None` when it is not one.
fn parse_dotted(text: &str) -> Option<TreePath> {
    let mut out = Vec::new();
    for part in text.split('.') {
        let (key, mut rest) = part.split_once('[').map_or((part, ""), |(k, r)| (k, r));
        if key.is_empty() {
            return None;
        }
        out.push(Seg::Key(key.to_string()));
        while !rest.is_empty() {
            let (i, r) = rest.split_once(']')?;
            out.push(Seg::Index(i.parse().ok()?));
            rest = r.strip_prefix('[').unwrap_or(r);
        }
    }
    Some(out)
}

fn get<'a>(doc: &'a Table, path: &[Seg]) -> Option<&'a Value> {
    let (Seg::Key(first), rest) = path.split_first()? else {
        return None;
    };
    let mut v = doc.get(first)?;
    for seg in rest {
        v = match (seg, v) {
            (Seg::Key(k), Value::Table(t)) => t.get(k)?,
            (Seg::Index(i), Value::Array(a)) => a.get(*i)?,
            _ => return None,
        };
    }
    Some(v)
}

/// Applies `f` to the holder of `path`'s last step (the root table for a top-level
/// key); false when the path does not exist.
fn edit(doc: &mut Table, path: &[Seg], f: impl FnOnce(&mut Value, &Seg) -> bool) -> bool {
    let Some((last, init)) = path.split_last() else {
        return false;
    };
    fn holder<'a>(v: &'a mut Value, path: &[Seg]) -> Option<&'a mut Value> {
        let Some((first, rest)) = path.split_first() else {
            return Some(v);
        };
        let next = match (first, v) {
            (Seg::Key(k), Value::Table(t)) => t.get_mut(k)?,
            (Seg::Index(i), Value::Array(a)) => a.get_mut(*i)?,
            _ => return None,
        };
        holder(next, rest)
    }
    let mut root = Value::Table(std::mem::take(doc));
    let done = holder(&mut root, init).is_some_and(|h| f(h, last));
    let Value::Table(t) = root else {
        unreachable!("the root stays a table")
    };
    *doc = t;
    done
}

/// What one mutation does to the scenario's tree.
#[derive(Clone, Debug)]
enum Op {
    Delete(TreePath),
    Set(TreePath, Value),
}

impl Op {
    fn path(&self) -> &[Seg] {
        match self {
            Op::Delete(p) | Op::Set(p, _) => p,
        }
    }

    fn apply(&self, doc: &mut Table) -> bool {
        match self {
            Op::Delete(p) => edit(doc, p, |h, last| match (h, last) {
                (Value::Table(t), Seg::Key(k)) => t.remove(k).is_some(),
                (Value::Array(a), Seg::Index(i)) if *i < a.len() => {
                    a.remove(*i);
                    true
                }
                _ => false,
            }),
            Op::Set(p, v) => edit(doc, p, |h, last| match (h, last) {
                (Value::Table(t), Seg::Key(k)) => {
                    t.insert(k.clone(), v.clone());
                    true
                }
                (Value::Array(a), Seg::Index(i)) if *i < a.len() => {
                    a[*i] = v.clone();
                    true
                }
                _ => false,
            }),
        }
    }

    fn describe(&self) -> String {
        match self {
            Op::Delete(p) => format!("delete {}", dotted(p)),
            Op::Set(p, v) => {
                let mut shown = v.to_string();
                if shown.len() > 60 {
                    let head: String = shown.chars().take(40).collect();
                    shown = format!("{head}... ({} bytes)", shown.len());
                }
                format!("{} = {shown}", dotted(p))
            }
        }
    }
}

/// One run to make: a scenario, what is changed in it, and how it is run.
struct Mutation {
    base: usize,
    ops: Vec<Op>,
    /// Without `--out`: the run goes to the default `runs/<name>-...`.
    default_out: bool,
    /// Must be refused (a point given the wrong number of coordinates).
    must_refuse: bool,
}

impl Mutation {
    /// The scenario, the mutations and how it was run, in a line.
    fn describe(&self, bases: &[(String, Table)]) -> String {
        let ops: Vec<String> = self.ops.iter().map(Op::describe).collect();
        let how = if self.default_out { " (no --out)" } else { "" };
        format!("{} [{}]{how}", bases[self.base].0, ops.join("; "))
    }
}

/// The shipped scenarios, cut to `STEPS` steps with their faults and blackouts moved
/// inside them; one per distinct shape (the same keys and tags), so near-copies such
/// as `ideal-fast` and `ideal-slow` are mutated once.
fn bases() -> Vec<(String, Table)> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(coverage_e2e::root().join("scenarios"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for f in files {
        let mut doc: Table = std::fs::read_to_string(&f).unwrap().parse().unwrap();
        shorten(&mut doc);
        if seen.insert(shape(&Value::Table(doc.clone()), "")) {
            let stem = f.file_stem().unwrap().to_string_lossy().into_owned();
            out.push((stem, doc));
        }
    }
    assert!(out.len() >= 5, "few distinct scenarios: {}", out.len());
    out
}

fn shorten(doc: &mut Table) {
    doc.insert("steps".into(), Value::Integer(STEPS));
    if let Some(Value::Table(faults)) = doc.get_mut("faults") {
        if let Some(Value::Array(kills)) = faults.get_mut("kill") {
            for k in kills.iter_mut() {
                let Value::Table(k) = k else { continue };
                k.insert("step".into(), Value::Integer(1));
                if k.contains_key("restart") {
                    k.insert("restart".into(), Value::Integer(3));
                }
            }
        }
        if let Some(Value::Table(chaos)) = faults.get_mut("chaos") {
            // Frequent enough to kill and restart within the few steps.
            chaos.insert("kill_rate".into(), Value::Float(0.5));
            chaos.insert("restart_after".into(), Value::Integer(1));
        }
    }
    if let Some(Value::Table(s)) = doc.get_mut("sensing")
        && s.contains_key("blackouts")
    {
        s.insert("blackouts".into(), toml_array([[1, 3]]));
    }
    if let Some(Value::Table(d)) = doc.get_mut("density")
        && let Some(Value::Table(s)) = d.get_mut("spread")
        && s.contains_key("over_steps")
    {
        s.insert("over_steps".into(), Value::Integer(STEPS));
    }
}

fn toml_array<const N: usize>(pairs: [[i64; 2]; N]) -> Value {
    Value::Array(
        pairs
            .iter()
            .map(|p| Value::Array(p.iter().map(|&v| Value::Integer(v)).collect()))
            .collect(),
    )
}

/// The keys of a tree and its string values (the tags), names and descriptions aside.
fn shape(v: &Value, at: &str) -> String {
    match v {
        Value::Table(t) => t
            .iter()
            .map(|(k, v)| format!("{at}.{k}{{{}}}", shape(v, &format!("{at}.{k}"))))
            .collect(),
        Value::Array(a) => a.first().map_or(String::new(), |v| shape(v, at)),
        Value::String(s) if at != ".name" && at != ".description" => s.clone(),
        _ => String::new(),
    }
}

/// Every node of the tree with its path: table keys, and the first and last element
/// of each array.
fn nodes(doc: &Table) -> Vec<(TreePath, Value)> {
    fn walk(v: &Value, path: &mut TreePath, out: &mut Vec<(TreePath, Value)>) {
        match v {
            Value::Table(t) => {
                for (k, v) in t {
                    path.push(Seg::Key(k.clone()));
                    out.push((path.clone(), v.clone()));
                    walk(v, path, out);
                    path.pop();
                }
            }
            Value::Array(a) => {
                let mut idx = vec![0];
                if a.len() > 1 {
                    idx.push(a.len() - 1);
                }
                for i in idx.into_iter().filter(|&i| i < a.len()) {
                    path.push(Seg::Index(i));
                    out.push((path.clone(), a[i].clone()));
                    walk(&a[i], path, out);
                    path.pop();
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(&Value::Table(doc.clone()), &mut Vec::new(), &mut out);
    out
}

fn floats(v: &[f64]) -> Value {
    Value::Array(v.iter().map(|&x| Value::Float(x)).collect())
}

fn nested_arrays(depth: usize) -> Value {
    let mut v = Value::Float(0.5);
    for _ in 0..depth {
        v = Value::Array(vec![v]);
    }
    v
}

fn nested_tables(depth: usize) -> Value {
    let mut v = Value::Float(0.5);
    for _ in 0..depth {
        let mut t = Table::new();
        t.insert("a".into(), v);
        v = Value::Table(t);
    }
    v
}

/// Values of the wrong type for anything, and deeply nested ones.
fn wrong_types() -> Vec<Value> {
    let mut one = Table::new();
    one.insert("zz".into(), Value::Integer(1));
    vec![
        Value::String("x".into()),
        Value::String("y".repeat(5000)),
        Value::Boolean(true),
        Value::Table(Table::new()),
        Value::Table(one),
        Value::Array(vec![]),
        Value::Datetime("1979-05-27T07:32:00Z".parse().unwrap()),
        nested_arrays(60),
        nested_arrays(3000),
        nested_tables(60),
        nested_tables(3000),
    ]
}

/// Extreme, boundary and non-finite numbers.
fn numbers() -> Vec<Value> {
    let f = [
        1e300,
        -1e300,
        1e-300,
        -1e-300,
        0.0,
        -0.0,
        -1.0,
        0.5,
        1.5,
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::MAX,
        f64::MIN_POSITIVE / 2.0,
        1e19,
    ];
    let i = [0, -1, 1, 2, i64::MAX, i64::MIN, 1 << 32, (1 << 53) + 1];
    f.iter()
        .map(|&x| Value::Float(x))
        .chain(i.iter().map(|&x| Value::Integer(x)))
        .collect()
}

/// Odd array shapes: wrong lengths, nesting, three-coordinate points, long arrays.
fn shapes() -> Vec<Value> {
    vec![
        floats(&[0.5]),
        floats(&[0.5, 0.5, 0.5]),
        floats(&[f64::NAN, 0.5]),
        Value::Array(vec![floats(&[0.5, 0.5])]),
        Value::Array(vec![floats(&[0.5, 0.5, 7.0])]),
        Value::Array(vec![floats(&[0.5, 0.5]), floats(&[0.5])]),
        Value::Array(vec![Value::Array(vec![])]),
        Value::Array(vec![Value::String("a".into()), Value::Float(0.5)]),
        Value::Array(vec![Value::Float(0.25); 2000]),
        Value::Array(vec![floats(&[0.1, 0.1]); 2000]),
    ]
}

/// Odd strings, for names, tags and controller names.
fn strings() -> Vec<Value> {
    [
        "",
        " ",
        "a\u{0}b",
        "x\ny",
        "ünïcödé",
        "../../x",
        "tvd-d99999999999999999999",
        "tvd-d-1",
        "tvd-d0",
        "TVD-D1",
        "lloyd ",
        "unicycle",
        "lemniscate",
        "consensus",
        "linear",
        "grid",
    ]
    .iter()
    .map(|s| Value::String(s.to_string()))
    .collect()
}

/// Names that look like paths, absolute ones under `abs` (which must stay absent).
fn path_names(abs: &Path) -> Vec<String> {
    vec![
        "../../x".into(),
        "../../../../x".into(),
        "..".into(),
        ".".into(),
        "".into(),
        "a/b".into(),
        "runs/../../x".into(),
        "x/..".into(),
        "~".into(),
        "a\\b".into(),
        ".hidden".into(),
        "n".repeat(300),
        format!("{}/x", abs.display()),
        abs.display().to_string(),
        "/".into(),
    ]
}

/// The single-mutation list of one scenario.
fn single_mutations(doc: &Table) -> Vec<(Op, bool)> {
    let mut out = Vec::new();
    for (path, value) in nodes(doc) {
        out.push((Op::Delete(path.clone()), false));
        let point = matches!(&value, Value::Array(a) if a.len() == 2
            && a.iter().all(|v| matches!(v, Value::Float(_) | Value::Integer(_))));
        let mut repl = wrong_types();
        match &value {
            Value::Float(_) | Value::Integer(_) => repl.extend(numbers()),
            Value::String(_) => repl.extend(strings()),
            Value::Array(_) => repl.extend(shapes()),
            _ => {}
        }
        for r in repl {
            // A point must have exactly two coordinates: any other array is refused.
            let must_refuse = point && matches!(r, Value::Array(_));
            out.push((Op::Set(path.clone(), r), must_refuse));
        }
        // An unknown key in every table.
        if let Value::Table(_) = value {
            let mut p = path.clone();
            p.push(Seg::Key("zz".into()));
            out.push((Op::Set(p, Value::Integer(1)), true));
        }
    }
    out.push((
        Op::Set(vec![Seg::Key("zz".into())], Value::Integer(1)),
        true,
    ));
    for (path, values) in absent_fields(doc) {
        for v in values {
            out.push((Op::Set(path.clone(), v), false));
        }
    }
    out
}

fn key_path(dotted: &str) -> TreePath {
    dotted.split('.').map(|k| Seg::Key(k.into())).collect()
}

fn table_of(pairs: &[(&str, Value)]) -> Value {
    Value::Table(
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect(),
    )
}

/// Optional fields the file leaves out, given odd values: each where its table is
/// present, and whole tables that bring one.
fn absent_fields(doc: &Table) -> Vec<(TreePath, Vec<Value>)> {
    let has = |p: &str| p.is_empty() || get(doc, &key_path(p)).is_some();
    let tag = |p: &str| {
        get(doc, &key_path(p))
            .and_then(Value::as_str)
            .map(String::from)
    };
    let mut out = Vec::new();
    let mut field = |p: &str, within: &str, values: Vec<Value>| {
        if has(within) && !has(p) {
            out.push((key_path(p), values));
        }
    };
    let odd = || {
        let mut v = numbers();
        v.extend([Value::String("x".into()), Value::Array(vec![])]);
        v
    };
    let mut points = shapes();
    points.extend([
        floats(&[1e300, 0.0]),
        floats(&[0.0, -1e300]),
        floats(&[0.5, 0.5]),
    ]);
    if tag("estimation.source").as_deref() == Some("consensus") {
        field("estimation.base_sigma", "estimation", odd());
    }
    if tag("target.path").as_deref() == Some("lemniscate") {
        field("target.centre", "target", points);
        field("target.phase", "target", odd());
    }
    if tag("dynamics.model").as_deref() == Some("unicycle") {
        field("dynamics.actuator_noise", "dynamics", odd());
        field("dynamics.localisation_noise", "dynamics", odd());
    }
    field("faults.settle_window", "faults", odd());
    field("faults.chaos.seed", "faults.chaos", odd());
    let mut blackouts = shapes();
    blackouts.extend([toml_array([[0, i64::MAX]]), toml_array([[2, 1]])]);
    field("sensing.blackouts", "sensing", blackouts);
    let number =
        |k: &str| -> Vec<Value> { numbers().into_iter().map(|v| table_of(&[(k, v)])).collect() };
    // Whole tables: a communication radius, what the controllers are told, a
    // spread given by sigma, and agents placed at random or on a grid.
    field("communication", "", number("radius"));
    field("told", "", number("velocity_scale"));
    field("told", "", number("velocity_rotation_deg"));
    if tag("density.spread.schedule").as_deref() == Some("constant") {
        out.push((key_path("density.spread"), number("sigma")));
    }
    let mut agents = number("count");
    agents.extend(
        numbers()
            .into_iter()
            .map(|v| table_of(&[("count", Value::Integer(16)), ("min_spacing", v)])),
    );
    // As many as a scenario may have where each agent hears only its radio
    // neighbours (swarm-64); elsewhere fewer, as with everyone heard, barrier
    // certificates or consensus filters the cost grows steeply with the count
    // (512 agents with certificates take seconds a step).
    let most = if has("communication") { 1024 } else { 128 };
    agents.extend([1, most].map(|n| {
        table_of(&[
            ("count", Value::Integer(n)),
            ("placement", Value::String("grid".into())),
        ])
    }));
    out.push((key_path("agents"), agents));
    out
}

/// A tiny seeded generator (splitmix64).
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

fn all_mutations(bases: &[(String, Table)], abs: &Path) -> Vec<Mutation> {
    let mut out = Vec::new();
    let singles: Vec<Vec<(Op, bool)>> = bases.iter().map(|(_, d)| single_mutations(d)).collect();
    for (b, list) in singles.iter().enumerate() {
        for (k, (op, must_refuse)) in list.iter().enumerate() {
            out.push(Mutation {
                base: b,
                ops: vec![op.clone()],
                // Every 16th also runs without `--out`.
                default_out: k % 16 == 0 || op.path() == [Seg::Key("name".into())],
                must_refuse: *must_refuse,
            });
        }
    }
    // Path-like names, with and without `--out`.
    for b in 0..bases.len() {
        for name in path_names(abs) {
            for default_out in [true, false] {
                out.push(Mutation {
                    base: b,
                    ops: vec![Op::Set(
                        vec![Seg::Key("name".into())],
                        Value::String(name.clone()),
                    )],
                    default_out,
                    must_refuse: false,
                });
            }
        }
    }
    // Seeded random combinations of two to four mutations of one scenario.
    let mut rng = SplitMix(0x5cea_a710);
    for c in 0..COMBINATIONS {
        let b = rng.below(bases.len());
        let n = 2 + rng.below(3);
        let ops = (0..n)
            .map(|_| singles[b][rng.below(singles[b].len())].0.clone())
            .collect();
        out.push(Mutation {
            base: b,
            ops,
            default_out: c % 4 == 0,
            must_refuse: false,
        });
    }
    out
}

/// How a run ended.
enum Outcome {
    Accepted,
    /// Refused, naming the mutated field (or its table or a field inside it).
    Refused,
    /// Refused, naming another field of the file it conflicts with.
    RefusedRelated,
    /// Not run: the mutated tree cannot be written as TOML.
    Skipped,
}

/// The field a scenario error names (`file: field `F`: ...`).
fn named_field(stderr: &str) -> Option<&str> {
    let start = stderr.find("field `")? + "field `".len();
    let len = stderr[start..].find("`: ")?;
    Some(&stderr[start..start + len])
}

/// Whether `a` is `b` or a table or element holding it.
fn holds(a: &str, b: &str) -> bool {
    b == a || (b.starts_with(a) && matches!(b.as_bytes()[a.len()], b'.' | b'['))
}

/// Every file and folder under `dir`, relative to it.
fn listing(dir: &Path) -> BTreeSet<PathBuf> {
    let mut out = BTreeSet::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                todo.push(p.clone());
            }
            out.insert(p.strip_prefix(dir).unwrap().to_path_buf());
        }
    }
    out
}

/// Runs one mutation in `case` (a fresh folder); the outcome, or why it failed.
fn run_one(m: &Mutation, bases: &[(String, Table)], case: &Path) -> Result<Outcome, String> {
    let mut doc = bases[m.base].1.clone();
    let applied: Vec<&Op> = m.ops.iter().filter(|op| op.apply(&mut doc)).collect();
    let Ok(text) = toml::to_string(&doc) else {
        return Ok(Outcome::Skipped);
    };
    // The working folder is two levels down so `../..` stays inside `case`.
    let cwd = case.join("w").join("cwd");
    std::fs::create_dir_all(&cwd).unwrap();
    std::fs::write(cwd.join(FILE), &text).unwrap();
    let out = cwd.join("out");
    let mut cmd = Command::new(bin("coordinator"));
    cmd.current_dir(&cwd).args(["simulate", FILE]);
    if !m.default_out {
        cmd.args(["--out", "out"]);
    }
    let o = std::panic::catch_unwind(AssertUnwindSafe(|| run_with_deadline(cmd, "", DEADLINE)))
        .map_err(|_| format!("did not finish within {DEADLINE:?} (its panic is above)"))?;
    let stderr = String::from_utf8_lossy(&o.stderr);
    if stderr.contains("panicked") {
        return Err(format!("panicked: {}", excerpt(&stderr)));
    }
    // What the run wrote: its folder, and nothing else beside the scenario.
    let run_dir = if m.default_out {
        let runs: Vec<PathBuf> = std::fs::read_dir(cwd.join("runs"))
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .collect();
        if runs.len() > 1 {
            return Err(format!("several folders under runs/: {runs:?}"));
        }
        runs.into_iter().next()
    } else {
        out.exists().then_some(out)
    };
    let allowed = |p: &Path| {
        let full = case.join(p);
        full == case.join("w")
            || full == cwd
            || full == cwd.join(FILE)
            || (m.default_out && full == cwd.join("runs"))
            || run_dir.as_ref().is_some_and(|d| full.starts_with(d))
    };
    let stray: Vec<PathBuf> = listing(case).into_iter().filter(|p| !allowed(p)).collect();
    if !stray.is_empty() {
        return Err(format!("wrote outside its folder: {stray:?}"));
    }
    match o.status.code() {
        None => Err(format!(
            "killed by a signal ({:?}): {}",
            o.status,
            excerpt(&stderr)
        )),
        Some(0) => {
            let Some(dir) = run_dir else {
                return Err("exit 0 without a run folder".into());
            };
            if !dir.join("summary.json").exists() {
                return Err(format!("exit 0 without {}/summary.json", dir.display()));
            }
            let summary = read_json(&dir.join("summary.json"));
            for key in ["H_tot", "H_final", "H_min"] {
                match summary[key].as_f64() {
                    Some(v) if v.is_finite() => {}
                    _ => return Err(format!("accepted with {key} = {}", summary[key])),
                }
            }
            if m.must_refuse {
                return Err("accepted, but must be refused".into());
            }
            Ok(Outcome::Accepted)
        }
        Some(_) => {
            let lines = stderr.trim_end().lines().count();
            if lines > MAX_ERROR_LINES || stderr.len() > MAX_ERROR_BYTES {
                return Err(format!(
                    "error of {lines} lines, {} bytes: {}",
                    stderr.len(),
                    excerpt(&stderr)
                ));
            }
            if let Some(dir) = run_dir {
                return Err(format!("refused but wrote {}", dir.display()));
            }
            judge_refusal(&stderr, &applied, &doc)
        }
    }
}

/// A refusal must name a field: the mutated one (or its table, or a field in it), or
/// another field of the file the mutation conflicts with.
fn judge_refusal(stderr: &str, applied: &[&Op], doc: &Table) -> Result<Outcome, String> {
    let mutated: Vec<String> = applied.iter().map(|op| dotted(op.path())).collect();
    let field = named_field(stderr);
    if let Some(f) = field {
        if mutated.iter().any(|m| holds(f, m) || holds(m, f)) {
            return Ok(Outcome::Refused);
        }
        // Another field of the file, or a missing one in one of its tables.
        if let Some(p) = parse_dotted(f)
            && (get(doc, &p).is_some()
                || (p.len() > 1 && matches!(get(doc, &p[..p.len() - 1]), Some(Value::Table(_)))))
        {
            return Ok(Outcome::RefusedRelated);
        }
    }
    // A syntax error (nested too deep for the parser) names no field: it must show
    // the key, at the start of the line it quotes.
    let shows_key = applied.iter().any(|op| {
        let key = op.path().iter().rev().find_map(|s| match s {
            Seg::Key(k) => Some(k),
            Seg::Index(_) => None,
        });
        key.is_some_and(|k| stderr.contains(k.as_str()))
    });
    if field == Some("(syntax)") && shows_key {
        return Ok(Outcome::Refused);
    }
    Err(format!(
        "refused without naming {}: {}",
        mutated.join(", "),
        excerpt(stderr)
    ))
}

fn excerpt(s: &str) -> String {
    let s = s.trim();
    if s.len() <= 400 {
        s.to_string()
    } else {
        let mut end = 400;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        format!("{}... ({} bytes)", &s[..end], s.len())
    }
}

#[test]
fn mutated_scenarios_run_or_are_refused_naming_the_field() {
    let started = Instant::now();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().to_path_buf();
    let abs = root.join("absolute-name");
    let bases = bases();

    // Every shortened scenario runs as it is: the mutations start from valid files.
    for (i, (name, _)) in bases.iter().enumerate() {
        let m = Mutation {
            base: i,
            ops: vec![],
            default_out: false,
            must_refuse: false,
        };
        let r = run_one(&m, &bases, &root.join(format!("base-{name}")));
        assert!(
            matches!(r, Ok(Outcome::Accepted)),
            "{name}, shortened: {:?}",
            r.err()
        );
    }

    let mutations = all_mutations(&bases, &abs);
    let next = AtomicUsize::new(0);
    let counts = [(); 5].map(|_| AtomicUsize::new(0));
    let failures: Mutex<Vec<String>> = Mutex::new(Vec::new());
    let slowest = Mutex::new((Duration::ZERO, String::new()));
    // Most of a run is waiting (for the process, and the deadline helper's polling
    // every 20 ms): several runs per core keep the cores busy. Each has its own folders.
    let threads = std::thread::available_parallelism().map_or(2, |n| 8 * n.get().min(4));
    std::thread::scope(|s| {
        for _ in 0..threads {
            // Deeply nested values are built, written and dropped recursively.
            std::thread::Builder::new()
                .stack_size(64 << 20)
                .spawn_scoped(s, || {
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        let Some(m) = mutations.get(k) else { break };
                        let case = root.join(format!("m{k}"));
                        let run_started = Instant::now();
                        let outcome = run_one(m, &bases, &case);
                        let took = run_started.elapsed();
                        let mut slow = slowest.lock().unwrap();
                        if took > slow.0 {
                            *slow = (took, m.describe(&bases));
                        }
                        drop(slow);
                        let slot = match outcome {
                            Ok(Outcome::Accepted) => 0,
                            Ok(Outcome::Refused) => 1,
                            Ok(Outcome::RefusedRelated) => 2,
                            Ok(Outcome::Skipped) => 3,
                            Err(why) => {
                                let m = m.describe(&bases);
                                failures.lock().unwrap().push(format!("{m}: {why}"));
                                4
                            }
                        };
                        counts[slot].fetch_add(1, Ordering::Relaxed);
                        let _ = std::fs::remove_dir_all(&case);
                    }
                })
                .unwrap();
        }
    });

    // Nothing appeared at the absolute names, or beside the cases.
    assert!(!abs.exists(), "{} was created", abs.display());
    let stray: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    let [accepted, refused, related, skipped, failed] = counts.map(|c| c.into_inner());
    let slow = slowest.into_inner().unwrap();
    eprintln!(
        "scenario fuzz: {} mutations of {} scenarios tried in {:.1} s on {threads} threads: \
         {accepted} accepted, {} refused ({refused} naming the mutated field, {related} a \
         field it conflicts with), {skipped} not writable as TOML, {failed} failed; \
         slowest run {:.1} s: {}",
        mutations.len(),
        bases.len(),
        started.elapsed().as_secs_f64(),
        refused + related,
        slow.0.as_secs_f64(),
        slow.1,
    );
    let failures = failures.into_inner().unwrap();
    assert!(
        failures.is_empty(),
        "{} of {} mutations failed:\n{}",
        failures.len(),
        mutations.len(),
        failures.join("\n")
    );
    assert!(
        stray.iter().all(|p| p
            .file_name()
            .unwrap()
            .to_string_lossy()
            .starts_with("base-")),
        "files beside the cases: {stray:?}"
    );
}
