//! The dependency rule of ARCHITECTURE.md: the leaves `proto envs nn stats`
//! depend on no other maskrl crate; `transport` only on leaves; the services
//! `learner actor evaluator` only on leaves and `transport`; the compositions `cli`,
//! `examples` and `python` may depend on anything but `tests`; nothing depends on `tests`.
//!
//! The same rule read from the source: each layered crate's `src/` names no
//! maskrl crate it may not depend on; the numeric crates name none of the
//! I/O crates their code-map entry rules out (`FORBIDDEN_CRATES`, checked in
//! `[dependencies]` and in the code); and only the modules listed in
//! `FILE_ACCESS_ALLOWED` touch the file system (`FILE_ACCESS`). The scan is
//! textual: comments, the contents of string and char literals, and every item
//! under `#[cfg(test)]` (with the files of `#[cfg(test)] mod name;`) are left
//! out, as are `tests/` folders, which are not under `src/`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

const LEAVES: &[&str] = &["proto", "envs", "nn", "stats"];
const SERVICES: &[&str] = &["learner", "actor", "evaluator"];
/// The links between services.
const WIRE: &[&str] = &["transport"];
/// Programs that compose the services (the `maskrl` binary, the library examples, the
/// Python extension).
const COMPOSITIONS: &[&str] = &["cli", "examples", "python"];
/// Support crates any crate may use in `[dev-dependencies]` only.
const DEV_SUPPORT: &[&str] = &["testkit"];

/// External crates a crate must not use, neither in `[dependencies]` nor in
/// its source (ARCHITECTURE.md, code map: what each crate "must not know").
/// A name covers its family: `tokio` also rules out `tokio-stream`
/// (`tokio_stream::` in code), and a path through a re-export
/// (`transport::tokio::spawn`) counts too.
const FORBIDDEN_CRATES: &[(&str, &[&str])] = &[
    ("envs", &["tokio", "tonic", "prost", "iceoryx2", "rusqlite"]),
    ("nn", &["tokio", "tonic", "prost", "iceoryx2", "rusqlite"]),
    ("stats", &["rusqlite", "tokio", "tonic"]),
    // The learner's algorithms are sans-io; it reaches the wire through `transport`.
    ("learner", &["tokio", "tonic", "rusqlite", "iceoryx2"]),
];

/// What touching the file system looks like in source text. A pattern that
/// starts with a letter matches at the start of a word only (`File::` does
/// not match `TempFile::`); `create_dir` also matches `create_dir_all`.
const FILE_ACCESS: &[&str] = &[
    "std::fs",
    "fs::",
    "File::",
    "OpenOptions",
    "create_dir",
    "read_to_string",
    "remove_dir",
    "rename(",
    // Probing the file system, or loading a library from it:
    "read_dir",
    "exists(",
    "try_exists(",
    "is_file(",
    "is_dir(",
    "canonicalize(",
    "libloading",
];

/// The crates whose file-system access is checked, each with the only files
/// (a path ending in `/` covers a folder) that may touch it, and why.
/// Crates not listed (`proto`, `evaluator` with its SQLite store, `cli`,
/// `testkit`, `tests`) are not checked.
const FILE_ACCESS_ALLOWED: &[(&str, &[(&str, &str)])] = &[
    (
        "envs",
        &[
            ("envs/src/vectors/mod.rs", "reads the golden vector files"),
            (
                "envs/src/procgen/mod.rs",
                "finds procgen's libenv.so and its assets folder",
            ),
            ("envs/src/procgen/ffi.rs", "loads procgen's libenv.so"),
            (
                "envs/src/metaworld/mod.rs",
                "finds the Python that scripts/setup-metaworld.sh set up for the workers",
            ),
            (
                "envs/src/curriculum.rs",
                "Curriculum::load reads a curriculum TOML by path",
            ),
            (
                "envs/src/render.rs",
                "Image::write_png writes a PNG (maskrl envs render)",
            ),
            (
                "envs/src/procgen/options.rs",
                "random_seed reads /dev/urandom, as procgen's unseeded mode does",
            ),
        ],
    ),
    (
        "nn",
        &[
            ("nn/src/snapshot.rs", "safetensors snapshots of a mask bank"),
            (
                "nn/src/bitpack.rs",
                "safetensors export of bit-packed masks",
            ),
        ],
    ),
    (
        "learner",
        &[
            (
                "learner/src/checkpoint.rs",
                "the one learner module that touches files",
            ),
            (
                "learner/src/lifelong/checkpoint.rs",
                "a run's checkpoint: the trainer's plus position, tapes, method files",
            ),
        ],
    ),
    (
        "transport",
        &[(
            "transport/src/grpc/security.rs",
            "reads the TLS certificate and key files given by path",
        )],
    ),
    ("actor", &[]),
    ("stats", &[]),
];

/// Whether `krate`'s `[dependencies]` may name the workspace crate `dep`.
fn may_depend(krate: &str, dep: &str) -> bool {
    let allowed = if LEAVES.contains(&krate) {
        false
    } else if WIRE.contains(&krate) {
        LEAVES.contains(&dep)
    } else if SERVICES.contains(&krate) {
        LEAVES.contains(&dep) || WIRE.contains(&dep)
    } else {
        COMPOSITIONS.contains(&krate) || krate == "tests"
    };
    allowed && dep != "tests" && !DEV_SUPPORT.contains(&dep)
}

/// The workspace members, as named in the root manifest.
fn members() -> Vec<String> {
    let manifest: toml::Table = std::fs::read_to_string(tests::workspace_root().join("Cargo.toml"))
        .unwrap()
        .parse()
        .unwrap();
    manifest["workspace"]["members"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap().to_owned())
        .collect()
}

/// Workspace crate name → the workspace crates in its `[dependencies]` and
/// `[dev-dependencies]`.
fn edges() -> BTreeMap<String, (Vec<String>, Vec<String>)> {
    let root = tests::workspace_root();
    let members = members();
    let mut out = BTreeMap::new();
    for member in &members {
        let crate_manifest: toml::Table =
            std::fs::read_to_string(root.join(member).join("Cargo.toml"))
                .unwrap()
                .parse()
                .unwrap();
        let name = crate_manifest["package"]["name"]
            .as_str()
            .unwrap()
            .to_owned();
        assert_eq!(&name, member, "crate folders are named as their package");
        let internal = |table: &str| -> Vec<String> {
            crate_manifest
                .get(table)
                .and_then(|t| t.as_table())
                .map(|t| t.keys().filter(|k| members.contains(k)).cloned().collect())
                .unwrap_or_default()
        };
        out.insert(
            name,
            (internal("dependencies"), internal("dev-dependencies")),
        );
    }
    out
}

#[test]
fn dependency_edges_follow_the_code_map() {
    let edges = edges();
    assert!(edges.contains_key("envs") && edges.contains_key("cli"));
    for (krate, (deps, dev_deps)) in &edges {
        for dep in deps {
            assert!(
                may_depend(krate, dep),
                "forbidden dependency edge {krate} -> {dep} (see ARCHITECTURE.md, code map)"
            );
        }
        for dep in dev_deps {
            assert!(
                dep != "tests",
                "nothing may depend on `tests` ({krate} does)"
            );
        }
    }
}

// ---------------------------------------------------------------------------
// The source scan.

/// One broken rule, at a line of a file.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Hit {
    /// 1-based.
    line: usize,
    /// What was found (`tokio`, `std::fs, fs::`).
    found: String,
}

/// What a rule forbids in source text.
enum Forbid<'a> {
    /// Any `FILE_ACCESS` pattern.
    FileAccess,
    /// Naming a crate of one of these families anywhere in a path (re-exports included).
    Crates(&'a [&'a str]),
    /// Naming one of these crates at the root of a path (`nn::x`, `use ::nn`), not a
    /// module of the same name further down (`crate::nn`, `foo::nn`).
    RootCrates(&'a [&'a str]),
}

fn is_ident(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// Overwrites `chars[from..to]` with spaces, keeping the line breaks.
fn blank(chars: &mut [char], from: usize, to: usize) {
    let to = to.min(chars.len());
    for c in chars[from.min(to)..to].iter_mut() {
        if *c != '\n' {
            *c = ' ';
        }
    }
}

/// A source file with its comments, the contents of its string and char literals and
/// its `#[cfg(test)]` items blanked out; offsets and lines stay where they were.
struct Code {
    chars: Vec<char>,
    /// `name` of every `#[cfg(test)] mod name;`: files of test code.
    test_mods: Vec<String>,
}

impl Code {
    fn parse(text: &str) -> Code {
        let mut chars = strip_comments_and_literals(text);
        let test_mods = blank_test_items(&mut chars);
        Code { chars, test_mods }
    }

    fn line_of(&self, at: usize) -> usize {
        1 + self.chars[..at].iter().filter(|&&c| c == '\n').count()
    }

    /// Identifiers with their offsets (number literals such as `1u8` are skipped).
    fn idents(&self) -> Vec<(usize, String)> {
        let mut out = Vec::new();
        let mut i = 0;
        while i < self.chars.len() {
            if is_ident(self.chars[i]) {
                let start = i;
                while i < self.chars.len() && is_ident(self.chars[i]) {
                    i += 1;
                }
                if !self.chars[start].is_ascii_digit() {
                    out.push((start, self.chars[start..i].iter().collect()));
                }
            } else {
                i += 1;
            }
        }
        out
    }

    /// The token that ends before `at` (`::`, a word, or one character) and where it
    /// starts; `""` at the start of the file.
    fn token_before(&self, at: usize) -> (String, usize) {
        let mut i = at;
        while i > 0 && self.chars[i - 1].is_whitespace() {
            i -= 1;
        }
        if i == 0 {
            return (String::new(), 0);
        }
        if i >= 2 && self.chars[i - 1] == ':' && self.chars[i - 2] == ':' {
            return ("::".into(), i - 2);
        }
        let end = i;
        while i > 0 && is_ident(self.chars[i - 1]) {
            i -= 1;
        }
        if i == end {
            i -= 1;
        }
        (self.chars[i..end].iter().collect(), i)
    }

    /// Whether `::` follows offset `at`, whitespace aside.
    fn path_follows(&self, at: usize) -> bool {
        let rest: String = self.chars[at..]
            .iter()
            .skip_while(|c| c.is_whitespace())
            .take(2)
            .collect();
        rest == "::"
    }

    /// Names declared with `mod name` anywhere in the file.
    fn modules(&self) -> Vec<String> {
        let idents = self.idents();
        idents
            .windows(2)
            .filter(|w| w[0].1 == "mod")
            .map(|w| w[1].1.clone())
            .collect()
    }

    fn violations(&self, forbid: &Forbid) -> Vec<Hit> {
        let mut by_line: BTreeMap<usize, Vec<String>> = BTreeMap::new();
        match forbid {
            Forbid::FileAccess => {
                for pattern in FILE_ACCESS {
                    let p: Vec<char> = pattern.chars().collect();
                    for at in 0..self.chars.len().saturating_sub(p.len() - 1) {
                        if self.chars[at..at + p.len()] == p[..]
                            && !(is_ident(p[0]) && at > 0 && is_ident(self.chars[at - 1]))
                        {
                            by_line
                                .entry(self.line_of(at))
                                .or_default()
                                .push(pattern.to_string());
                        }
                    }
                }
            }
            Forbid::Crates(names) | Forbid::RootCrates(names) => {
                let root_only = matches!(forbid, Forbid::RootCrates(_));
                for (at, word) in self.idents() {
                    let named = names
                        .iter()
                        .any(|n| word == *n || (!root_only && word.starts_with(&format!("{n}_"))));
                    if !named {
                        continue;
                    }
                    let (before, before_at) = self.token_before(at);
                    // `::name` at the start of a path (`use ::name`, `{ ::name`) is a crate.
                    let (before, at_root) = if before == "::" {
                        let (first, _) = self.token_before(before_at);
                        let punctuation = !first.chars().all(is_ident) || first.is_empty();
                        let rooted =
                            first == "use" || (punctuation && first != ">" && first != ")");
                        (first, rooted)
                    } else {
                        (before, true)
                    };
                    let used =
                        self.path_follows(at + word.len()) || before == "use" || before == "crate";
                    if used && (at_root || !root_only) {
                        by_line.entry(self.line_of(at)).or_default().push(word);
                    }
                }
            }
        }
        by_line
            .into_iter()
            .map(|(line, mut found)| {
                found.sort();
                found.dedup();
                Hit {
                    line,
                    found: found.join(", "),
                }
            })
            .collect()
    }
}

/// `text` as characters, with comments (`//`, nested `/* */`, doc comments) and the
/// contents of string, raw string and char literals replaced by spaces.
fn strip_comments_and_literals(text: &str) -> Vec<char> {
    let src: Vec<char> = text.chars().collect();
    let mut out = src.clone();
    let n = src.len();
    let at = |i: usize| src.get(i).copied();
    let mut i = 0;
    while i < n {
        let c = src[i];
        if c == '/' && at(i + 1) == Some('/') {
            let end = (i..n).find(|&j| src[j] == '\n').unwrap_or(n);
            blank(&mut out, i, end);
            i = end;
        } else if c == '/' && at(i + 1) == Some('*') {
            let (mut depth, mut j) = (0usize, i);
            while j < n {
                if src[j] == '/' && at(j + 1) == Some('*') {
                    depth += 1;
                    j += 2;
                } else if src[j] == '*' && at(j + 1) == Some('/') {
                    depth -= 1;
                    j += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    j += 1;
                }
            }
            blank(&mut out, i, j);
            i = j;
        } else if c == '"' {
            let mut j = i + 1;
            while j < n && src[j] != '"' {
                j += if src[j] == '\\' { 2 } else { 1 };
            }
            blank(&mut out, i + 1, j);
            i = j + 1;
        } else if c == '\'' {
            if at(i + 1) == Some('\\') {
                let end = (i + 3..n).find(|&j| src[j] == '\'').unwrap_or(n);
                blank(&mut out, i + 1, end);
                i = end + 1;
            } else if at(i + 2) == Some('\'') {
                blank(&mut out, i + 1, i + 2);
                i += 3;
            } else {
                i += 1; // a lifetime
            }
        } else if is_ident(c) {
            let start = i;
            while i < n && is_ident(src[i]) {
                i += 1;
            }
            let word: String = src[start..i].iter().collect();
            if word == "r" || word == "br" {
                let mut j = i;
                while at(j) == Some('#') {
                    j += 1;
                }
                let hashes = j - i;
                if at(j) == Some('"') {
                    let closes =
                        |k: usize| src[k] == '"' && (1..=hashes).all(|h| at(k + h) == Some('#'));
                    let end = (j + 1..n).find(|&k| closes(k)).unwrap_or(n);
                    blank(&mut out, j + 1, end);
                    i = end + 1 + hashes;
                }
            }
        } else {
            i += 1;
        }
    }
    out
}

/// Blanks out every `#[cfg(test)]` attribute that starts a line, with the item it
/// annotates (up to its `;` or its closing brace), and returns the names of the
/// modules so declared in other files (`#[cfg(test)] mod tests;`).
fn blank_test_items(chars: &mut [char]) -> Vec<String> {
    let attr: Vec<char> = "#[cfg(test)]".chars().collect();
    let mut mods = Vec::new();
    let mut line_start = 0;
    while line_start < chars.len() {
        let first = (line_start..chars.len())
            .find(|&j| chars[j] == '\n' || !chars[j].is_whitespace())
            .unwrap_or(chars.len());
        if chars[first..].starts_with(&attr) {
            let item_start = first + attr.len();
            let end = item_end(chars, item_start);
            let item: String = chars[item_start..end].iter().collect();
            if let Some(name) = declared_module(&item) {
                mods.push(name);
            }
            blank(chars, first, end);
        }
        line_start = (line_start..chars.len())
            .find(|&j| chars[j] == '\n')
            .map_or(chars.len(), |j| j + 1);
    }
    mods
}

/// One past the end of the item that starts at `from`: its `;` outside brackets, or
/// the brace that closes its body.
fn item_end(chars: &[char], from: usize) -> usize {
    let mut depth = 0i64;
    for (j, &c) in chars.iter().enumerate().skip(from) {
        match c {
            '(' | '[' | '{' => depth += 1,
            ')' | ']' => depth -= 1,
            '}' => {
                depth -= 1;
                if depth == 0 {
                    return j + 1;
                }
            }
            ';' if depth == 0 => return j + 1,
            _ => {}
        }
    }
    chars.len()
}

/// `name` if `item` is `[attributes] [pub[(…)]] mod name;`.
fn declared_module(item: &str) -> Option<String> {
    let mut s = item.trim();
    while s.starts_with("#[") {
        let chars: Vec<char> = s.chars().collect();
        let end = item_end(&chars, 0);
        s = s[chars[..end].iter().map(|c| c.len_utf8()).sum::<usize>()..].trim_start();
    }
    if let Some(rest) = s.strip_prefix("pub") {
        s = rest.trim_start();
        if s.starts_with('(') {
            s = s[s.find(')')? + 1..].trim_start();
        }
    }
    let name = s.strip_prefix("mod")?.strip_suffix(';')?.trim();
    (!name.is_empty() && name.chars().all(is_ident)).then(|| name.to_owned())
}

/// The violations of `forbid` in the source `text`.
fn violations(text: &str, forbid: &Forbid) -> Vec<Hit> {
    Code::parse(text).violations(forbid)
}

/// The workspace-relative paths of the files that `#[cfg(test)] mod name;` in the file
/// at `path` declares: `name.rs` and everything under `name/`, beside `lib.rs`,
/// `main.rs` or `mod.rs`, else in the folder named after the file.
fn test_module_paths(path: &str, name: &str) -> (String, String) {
    let (dir, file) = path.rsplit_once('/').unwrap_or(("", path));
    let stem = file.strip_suffix(".rs").unwrap_or(file);
    let base = if ["lib", "main", "mod"].contains(&stem) {
        dir.to_owned()
    } else {
        format!("{dir}/{stem}")
    };
    (format!("{base}/{name}.rs"), format!("{base}/{name}/"))
}

/// A crate's `src/**/*.rs` that is not test code, as (workspace-relative path, code,
/// original lines), sorted by path.
fn crate_sources(krate: &str) -> Vec<(String, Code, Vec<String>)> {
    fn walk(dir: &Path, rel: &str, out: &mut Vec<(String, String)>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .map(|e| e.unwrap())
            .collect();
        entries.sort_by_key(|e| e.file_name());
        for entry in entries {
            let name = entry.file_name().to_string_lossy().into_owned();
            let path = entry.path();
            let rel = format!("{rel}/{name}");
            if path.is_dir() {
                if name != "tests" {
                    walk(&path, &rel, out);
                }
            } else if name.ends_with(".rs") {
                out.push((rel, std::fs::read_to_string(&path).unwrap()));
            }
        }
    }
    let root = tests::workspace_root();
    let mut files = Vec::new();
    walk(
        &root.join(krate).join("src"),
        &format!("{krate}/src"),
        &mut files,
    );
    let parsed: Vec<(String, Code, Vec<String>)> = files
        .into_iter()
        .map(|(path, text)| {
            let lines = text.lines().map(str::to_owned).collect();
            (path, Code::parse(&text), lines)
        })
        .collect();
    let mut test_files = BTreeSet::new();
    let mut test_dirs = Vec::new();
    for (path, code, _) in &parsed {
        for name in &code.test_mods {
            let (file, dir) = test_module_paths(path, name);
            test_files.insert(file.clone());
            test_files.insert(format!("{dir}mod.rs"));
            test_dirs.push(dir);
        }
    }
    parsed
        .into_iter()
        .filter(|(path, _, _)| {
            !test_files.contains(path) && !test_dirs.iter().any(|d| path.starts_with(d.as_str()))
        })
        .collect()
}

/// "crate: file:line: rule `rule` (found): `the line` (see ARCHITECTURE.md, where)".
fn report(krate: &str, path: &str, lines: &[String], hit: &Hit, rule: &str, see: &str) -> String {
    let text = lines.get(hit.line - 1).map_or("", |l| l.trim());
    format!(
        "{krate}: {path}:{}: rule `{rule}` (found {}): `{text}` (see ARCHITECTURE.md, {see})",
        hit.line, hit.found
    )
}

fn assert_none(failures: Vec<String>) {
    assert!(
        failures.is_empty(),
        "{} architecture violation(s):\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// Whether the dependency `key` (with its `package = …`, if renamed) belongs to one of
/// the `families`.
fn in_family(families: &[&str], key: &str, package: Option<&str>) -> Option<String> {
    [Some(key), package].into_iter().flatten().find_map(|name| {
        let norm = name.replace('-', "_");
        families
            .iter()
            .any(|f| norm == *f || norm.starts_with(&format!("{f}_")))
            .then(|| name.to_owned())
    })
}

/// The dependencies of the manifest `text` that belong to `families`, in `[dependencies]`
/// and `[target.*.dependencies]`, with their lines.
fn manifest_violations(text: &str, families: &[&str]) -> Vec<Hit> {
    let manifest: toml::Table = text.parse().unwrap();
    let mut tables: Vec<(String, &toml::Table)> = Vec::new();
    if let Some(t) = manifest.get("dependencies").and_then(|t| t.as_table()) {
        tables.push(("dependencies".into(), t));
    }
    if let Some(targets) = manifest.get("target").and_then(|t| t.as_table()) {
        for (cfg, target) in targets {
            if let Some(t) = target.get("dependencies").and_then(|t| t.as_table()) {
                tables.push((format!("target.{cfg}.dependencies"), t));
            }
        }
    }
    let mut hits = Vec::new();
    for (table, deps) in tables {
        for (key, spec) in deps {
            let package = spec.get("package").and_then(|p| p.as_str());
            if let Some(found) = in_family(families, key, package) {
                hits.push(Hit {
                    line: manifest_line(text, key),
                    found: format!("`{found}` in [{table}]"),
                });
            }
        }
    }
    hits
}

/// The first line of `text` that declares the dependency `key` (`key = …`, `key.…`,
/// `[dependencies.key]`); 1 if none does.
fn manifest_line(text: &str, key: &str) -> usize {
    text.lines()
        .position(|line| {
            let line = line.trim();
            let header = line.trim_start_matches('[').trim_end_matches(']');
            header.ends_with(&format!("dependencies.{key}"))
                || line
                    .strip_prefix(key)
                    .is_some_and(|rest| rest.trim_start().starts_with(['=', '.']))
        })
        .map_or(1, |i| i + 1)
}

#[test]
fn crates_use_no_forbidden_external_crate() {
    let root = tests::workspace_root();
    let mut failures = Vec::new();
    for (krate, families) in FORBIDDEN_CRATES {
        let rule = format!("{krate} does not use {}", families.join("/"));
        let manifest_path = format!("{krate}/Cargo.toml");
        let manifest = std::fs::read_to_string(root.join(&manifest_path)).unwrap();
        let lines: Vec<String> = manifest.lines().map(str::to_owned).collect();
        for hit in manifest_violations(&manifest, families) {
            failures.push(report(
                krate,
                &manifest_path,
                &lines,
                &hit,
                &rule,
                "code map",
            ));
        }
        let sources = crate_sources(krate);
        assert!(
            !sources.is_empty(),
            "{krate} has no source under {krate}/src"
        );
        for (path, code, lines) in &sources {
            for hit in code.violations(&Forbid::Crates(families)) {
                failures.push(report(krate, path, lines, &hit, &rule, "code map"));
            }
        }
    }
    assert_none(failures);
}

#[test]
fn source_names_only_the_maskrl_crates_its_layer_allows() {
    let members = members();
    let mut failures = Vec::new();
    for krate in LEAVES.iter().chain(WIRE).chain(SERVICES) {
        let sources = crate_sources(krate);
        // A module that shares a crate's name (`mod store`) is not that crate.
        let local: BTreeSet<String> = sources.iter().flat_map(|(_, c, _)| c.modules()).collect();
        let forbidden: Vec<&str> = members
            .iter()
            .map(String::as_str)
            .filter(|m| m != krate && !may_depend(krate, m) && !local.contains(*m))
            .collect();
        let rule = if forbidden.len() + 1 == members.len() {
            format!("{krate} is a leaf: it names no other maskrl crate")
        } else {
            format!("{krate} names none of {}", forbidden.join("/"))
        };
        for (path, code, lines) in &sources {
            for hit in code.violations(&Forbid::RootCrates(&forbidden)) {
                failures.push(report(krate, path, lines, &hit, &rule, "dependency rule"));
            }
        }
    }
    assert_none(failures);
}

/// Whether `path` is in `allowed` (a crate's `FILE_ACCESS_ALLOWED` entry).
fn may_touch_files(path: &str, allowed: &[(&str, &str)]) -> bool {
    allowed
        .iter()
        .any(|(p, _)| path == *p || (p.ends_with('/') && path.starts_with(p)))
}

#[test]
fn only_named_modules_touch_the_file_system() {
    let mut failures = Vec::new();
    for (krate, allowed) in FILE_ACCESS_ALLOWED {
        let rule = if allowed.is_empty() {
            format!("no {krate} module touches the file system")
        } else {
            let names: Vec<&str> = allowed.iter().map(|(p, _)| *p).collect();
            format!("only {} touch the file system", names.join(", "))
        };
        for (path, code, lines) in &crate_sources(krate) {
            if may_touch_files(path, allowed) {
                continue;
            }
            for hit in code.violations(&Forbid::FileAccess) {
                failures.push(report(
                    krate,
                    path,
                    lines,
                    &hit,
                    &rule,
                    "invariants: sans-io",
                ));
            }
        }
    }
    assert_none(failures);
}

// ---------------------------------------------------------------------------
// The checks above can fail.

#[test]
fn file_access_is_found_in_code_only() {
    let hits = |text| violations(text, &Forbid::FileAccess);
    let code = "fn f() {\n    let t = std::fs::read_to_string(p)?;\n}\n";
    assert_eq!(
        hits(code),
        [Hit {
            line: 2,
            found: "fs::, read_to_string, std::fs".into()
        }]
    );
    assert_eq!(
        hits("use std::fs::File;\nlet f = File::create(p);")[1].line,
        2
    );
    assert_eq!(
        hits("std::fs::rename(a, b)\n")[0].found,
        "fs::, rename(, std::fs"
    );
    assert_eq!(hits("let o = OpenOptions::new();")[0].found, "OpenOptions");
    assert_eq!(hits("if dir.exists() {}")[0].found, "exists(");
    assert_eq!(hits("use libloading::Library;")[0].found, "libloading");
    // Not file access: other words, comments, literals.
    assert!(hits("let t = TempFile::new(); let s = prefs::x; my_rename(a);").is_empty());
    assert!(hits("// std::fs::read(p)\n/* File::open(p) /* nested */ fs:: */\n").is_empty());
    assert!(hits("/// let t = std::fs::read(p);\n//! fs::write(p)\nfn f() {}").is_empty());
    assert!(hits(r##"let s = "std::fs"; let r = r#"File::open("x")"#; let q = '"';"##).is_empty());
    assert!(hits("let s = \"a \\\" fs:: \"; let c = '\\''; fn f<'a>(x: &'a str) {}").is_empty());
}

#[test]
fn test_items_are_exempt_and_code_after_them_is_not() {
    let hits = |text| violations(text, &Forbid::FileAccess);
    let tail = "fn f() {}\n\n#[cfg(test)]\nmod tests {\n    fn g() { std::fs::read(p); }\n}\n";
    assert!(hits(tail).is_empty());
    let middle = "#[cfg(test)]\nfn helper() -> [u8; 2] { std::fs::read(p) }\n\
                  #[cfg(test)]\nuse std::fs::File;\n\
                  #[cfg(test)]\n#[allow(dead_code)]\nconst X: [u8; 1] = [0];\n\
                  fn real() { std::fs::remove_dir_all(p); }\n";
    assert_eq!(hits(middle)[0].line, 8);
    assert_eq!(hits(middle).len(), 1);
    assert_eq!(
        Code::parse(
            "#[cfg(test)]\nmod tests;\n#[cfg(test)]\npub(crate) mod gradcheck;\nmod real;\n"
        )
        .test_mods,
        ["tests", "gradcheck"]
    );
    assert_eq!(
        test_module_paths("envs/src/ctgraph/mod.rs", "tests"),
        (
            "envs/src/ctgraph/tests.rs".into(),
            "envs/src/ctgraph/tests/".into()
        )
    );
    assert_eq!(
        test_module_paths("nn/src/lib.rs", "gradcheck"),
        ("nn/src/gradcheck.rs".into(), "nn/src/gradcheck/".into())
    );
    assert_eq!(
        test_module_paths("envs/src/registry.rs", "tests"),
        (
            "envs/src/registry/tests.rs".into(),
            "envs/src/registry/tests/".into()
        )
    );
}

#[test]
fn crate_names_are_found_in_paths() {
    let io = ["tokio", "tonic", "iceoryx2"];
    let hits = |text| violations(text, &Forbid::Crates(&io));
    assert_eq!(hits("use tokio::sync::mpsc;")[0].found, "tokio");
    assert_eq!(hits("#[tokio::main]\nasync fn main() {}")[0].line, 1);
    assert_eq!(
        hits("let s = tokio_stream::iter(v);")[0].found,
        "tokio_stream"
    );
    assert_eq!(hits("transport::tokio::spawn(f);")[0].found, "tokio");
    assert_eq!(hits("use iceoryx2;\nextern crate tonic;").len(), 2);
    assert_eq!(hits("use ::tonic::Status;")[0].found, "tonic");
    assert!(
        hits("let tokio = 1; // tokio::spawn\nlet s = \"tonic::x\"; let tokios = 2;").is_empty()
    );

    let maskrl = ["nn", "stats", "transport"];
    let roots = |text| violations(text, &Forbid::RootCrates(&maskrl));
    assert_eq!(roots("use nn::Policy;")[0].found, "nn");
    assert_eq!(
        roots("fn f(p: &nn::MlpSnapshot) {}\nuse { stats::welch };").len(),
        2
    );
    assert_eq!(roots("use ::transport::Unroll;")[0].found, "transport");
    assert!(roots("use crate::nn::x; use super::stats; let t = a::nn::b; mod nn;").is_empty());
    assert!(roots("/// use nn::Policy;\nlet s = \"stats::x\";").is_empty());
}

#[test]
fn manifest_dependencies_are_checked() {
    let toml = "[package]\nname = \"x\"\n\n[dependencies]\nrand = \"0.9\"\n\
                tokio-stream.workspace = true\nsql = { package = \"rusqlite\", version = \"0.44\" }\n\n\
                [dev-dependencies]\ntokio = \"1\"\n\n\
                [target.'cfg(unix)'.dependencies.tonic]\nversion = \"0.14\"\n";
    let hits = manifest_violations(toml, &["tokio", "rusqlite", "tonic"]);
    let lines: Vec<usize> = hits.iter().map(|h| h.line).collect();
    assert_eq!(hits.len(), 3, "{hits:?}");
    assert!(
        lines.contains(&6) && lines.contains(&7) && lines.contains(&12),
        "{hits:?}"
    );
    assert!(hits.iter().any(|h| h.found.contains("rusqlite")));
}

#[test]
fn allowlists_cover_files_and_folders() {
    let learner = FILE_ACCESS_ALLOWED
        .iter()
        .find(|(k, _)| *k == "learner")
        .unwrap()
        .1;
    assert!(may_touch_files("learner/src/checkpoint.rs", learner));
    assert!(may_touch_files(
        "learner/src/lifelong/checkpoint.rs",
        learner
    ));
    assert!(!may_touch_files("learner/src/trainer.rs", learner));
    assert!(!may_touch_files(
        "learner/src/lifelong/checkpointing.rs",
        learner
    ));
    // A path ending in `/` covers the folder.
    let folder = [("envs/src/vectors/", "golden files")];
    assert!(may_touch_files("envs/src/vectors/replay.rs", &folder));
    assert!(!may_touch_files("envs/src/vectors.rs", &folder));
    let msg = report(
        "learner",
        "learner/src/trainer.rs",
        &["  std::fs::read(p);".into()],
        &Hit {
            line: 1,
            found: "std::fs".into(),
        },
        "only x touch the file system",
        "invariants: sans-io",
    );
    assert_eq!(
        msg,
        "learner: learner/src/trainer.rs:1: rule `only x touch the file system` (found std::fs): \
         `std::fs::read(p);` (see ARCHITECTURE.md, invariants: sans-io)"
    );
}
