//! The options of one procgen libenv instance (SPEC.md §6.3, option table).
//!
//! Defaults are the paper's train-task values: 200 levels from level 0, easy mode, stepped in
//! the caller's thread. The only option without a default is `env_name`. `rand_seed` left unset
//! draws a fresh seed from the OS, as procgen's `SystemRandom` does.
//!
//! Everything libenv would reject with an abort (an unknown game, a mode the game lacks, a
//! negative level) is rejected here with an [`EnvError`] instead.

use std::fmt;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::ffi::OptionValue;
use crate::EnvError;

/// The games of procgen 0.10.7 (`procgen/env.py` `ENV_NAMES`).
pub const GAMES: &[&str] = &[
    "bigfish",
    "bossfight",
    "caveflyer",
    "chaser",
    "climber",
    "coinrun",
    "dodgeball",
    "fruitbot",
    "heist",
    "jumper",
    "leaper",
    "maze",
    "miner",
    "ninja",
    "plunder",
    "starpilot",
];

/// The six games of the paper's ProcGen curriculum, in curriculum order (SPEC.md §7).
pub const CURRICULUM_GAMES: &[&str] = &[
    "climber",
    "dodgeball",
    "ninja",
    "starpilot",
    "bigfish",
    "fruitbot",
];

/// The level distribution (`distribution_mode`). Serialised by name; the integer codes libenv
/// uses (0, 1, 2, 10) are accepted on input as well, as the vector files write them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DistributionMode {
    #[default]
    Easy,
    Hard,
    Extreme,
    Memory,
}

impl DistributionMode {
    const ALL: [DistributionMode; 4] = [Self::Easy, Self::Hard, Self::Extreme, Self::Memory];

    /// The code libenv takes.
    pub fn code(self) -> i32 {
        match self {
            Self::Easy => 0,
            Self::Hard => 1,
            Self::Extreme => 2,
            Self::Memory => 10,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Easy => "easy",
            Self::Hard => "hard",
            Self::Extreme => "extreme",
            Self::Memory => "memory",
        }
    }

    /// The games that have this mode (procgen `Game::parse_options`); `None` means all.
    fn games(self) -> Option<&'static [&'static str]> {
        match self {
            Self::Easy | Self::Hard => None,
            Self::Extreme => Some(&["chaser", "dodgeball", "leaper", "starpilot"]),
            Self::Memory => Some(&["caveflyer", "dodgeball", "heist", "jumper", "maze", "miner"]),
        }
    }
}

impl fmt::Display for DistributionMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl Serialize for DistributionMode {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for DistributionMode {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Repr {
            Name(String),
            Code(i64),
        }
        let found = match Repr::deserialize(d)? {
            Repr::Name(n) => Self::ALL.into_iter().find(|m| m.name() == n).ok_or(n),
            Repr::Code(c) => Self::ALL
                .into_iter()
                .find(|m| i64::from(m.code()) == c)
                .ok_or_else(|| c.to_string()),
        };
        found.map_err(|bad| {
            serde::de::Error::custom(format!(
                "unknown distribution_mode `{bad}`; expected easy (0), hard (1), extreme (2) or memory (10)"
            ))
        })
    }
}

/// Options of one libenv instance. Field names are libenv's option names.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcgenOptions {
    /// One of [`GAMES`], without `-v0`.
    pub env_name: String,
    /// Number of distinct levels; 0 means the full (unbounded) distribution.
    #[serde(default = "default_num_levels")]
    pub num_levels: u32,
    /// First level seed of the `num_levels` used.
    #[serde(default)]
    pub start_level: u32,
    #[serde(default)]
    pub distribution_mode: DistributionMode,
    /// Seeds the level-seed generator; `None` draws a fresh seed from the OS when the env is made.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rand_seed: Option<i32>,
    /// 0 steps every game inside `act`, in the calling thread.
    #[serde(default)]
    pub num_threads: u32,
    #[serde(default = "default_num_actions")]
    pub num_actions: u32,
    /// After a completed level, go to the next seed instead of a random one.
    #[serde(default)]
    pub use_sequential_levels: bool,
    #[serde(default)]
    pub debug_mode: i32,
    /// Must stay false: it adds a 512×512 info frame this wrapper has no buffer for.
    #[serde(default)]
    pub render_human: bool,
    #[serde(default = "yes")]
    pub center_agent: bool,
    #[serde(default)]
    pub use_generated_assets: bool,
    #[serde(default)]
    pub use_monochrome_assets: bool,
    #[serde(default)]
    pub restrict_themes: bool,
    #[serde(default = "yes")]
    pub use_backgrounds: bool,
    #[serde(default)]
    pub paint_vel_info: bool,
    /// The assets directory; `None` means the `assets` folder beside the library's `prebuilt`
    /// folder (the wheel's layout, which the fetch script keeps). libenv reads it only for the
    /// first env made in a process.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resource_root: Option<PathBuf>,
}

fn default_num_levels() -> u32 {
    200
}

fn default_num_actions() -> u32 {
    15
}

fn yes() -> bool {
    true
}

impl ProcgenOptions {
    /// The paper's train task for `game`: 200 levels from 0, easy, a random seed.
    pub fn train(game: &str) -> Self {
        ProcgenOptions {
            env_name: game.to_owned(),
            num_levels: default_num_levels(),
            start_level: 0,
            distribution_mode: DistributionMode::Easy,
            rand_seed: None,
            num_threads: 0,
            num_actions: default_num_actions(),
            use_sequential_levels: false,
            debug_mode: 0,
            render_human: false,
            center_agent: true,
            use_generated_assets: false,
            use_monochrome_assets: false,
            restrict_themes: false,
            use_backgrounds: true,
            paint_vel_info: false,
            resource_root: None,
        }
    }

    /// The paper's test task for `game`: the same, over the full level distribution.
    pub fn test(game: &str) -> Self {
        ProcgenOptions {
            num_levels: 0,
            ..Self::train(game)
        }
    }

    /// Checks every value libenv would abort on.
    pub fn validate(&self) -> Result<(), EnvError> {
        if !GAMES.contains(&self.env_name.as_str()) {
            return Err(EnvError::invalid(
                "env_name",
                format!("{:?}", self.env_name),
                format!("unknown procgen game; known: {}", GAMES.join(", ")),
            ));
        }
        if let Some(games) = self.distribution_mode.games()
            && !games.contains(&self.env_name.as_str())
        {
            return Err(EnvError::invalid(
                "distribution_mode",
                self.distribution_mode,
                format!(
                    "`{}` has no such mode; games with it: {}",
                    self.env_name,
                    games.join(", ")
                ),
            ));
        }
        let level_end = u64::from(self.start_level) + u64::from(self.num_levels);
        if level_end > i32::MAX as u64 {
            return Err(EnvError::invalid(
                "start_level + num_levels",
                level_end,
                "must fit in an i32",
            ));
        }
        if !(1..=15).contains(&self.num_actions) {
            return Err(EnvError::invalid(
                "num_actions",
                self.num_actions,
                "procgen games have 15 action combos: must be in 1..=15",
            ));
        }
        if self.num_threads > 256 {
            return Err(EnvError::invalid(
                "num_threads",
                self.num_threads,
                "must be at most 256",
            ));
        }
        if self.render_human {
            return Err(EnvError::invalid(
                "render_human",
                true,
                "not supported (it adds a 512x512 info frame); render the 64x64 observation instead",
            ));
        }
        if let Some(root) = &self.resource_root {
            root.to_str().ok_or_else(|| {
                EnvError::invalid("resource_root", root.display(), "must be valid UTF-8")
            })?;
        }
        Ok(())
    }

    /// The libenv option list, in the vector files' order, plus `resource_root`.
    ///
    /// `rand_seed` must be resolved (`Some`); `assets` is the resource root to use when
    /// `resource_root` is unset.
    pub(crate) fn to_libenv(
        &self,
        rand_seed: i32,
        assets: &Path,
    ) -> Vec<(&'static str, OptionValue)> {
        use OptionValue::{Bool, Int, Str};
        let int = |v: u32| Int(i32::try_from(v).expect("validated to fit in an i32"));
        let root = self.resource_root.as_deref().unwrap_or(assets);
        let mut root = root.to_string_lossy().into_owned();
        // libenv concatenates file names onto the root.
        if !root.ends_with('/') {
            root.push('/');
        }
        vec![
            ("env_name", Str(self.env_name.clone())),
            ("num_levels", int(self.num_levels)),
            ("start_level", int(self.start_level)),
            ("num_actions", int(self.num_actions)),
            ("use_sequential_levels", Bool(self.use_sequential_levels)),
            ("debug_mode", Int(self.debug_mode)),
            ("rand_seed", Int(rand_seed)),
            ("num_threads", int(self.num_threads)),
            ("render_human", Bool(self.render_human)),
            ("center_agent", Bool(self.center_agent)),
            ("use_generated_assets", Bool(self.use_generated_assets)),
            ("use_monochrome_assets", Bool(self.use_monochrome_assets)),
            ("restrict_themes", Bool(self.restrict_themes)),
            ("use_backgrounds", Bool(self.use_backgrounds)),
            ("paint_vel_info", Bool(self.paint_vel_info)),
            ("distribution_mode", Int(self.distribution_mode.code())),
            ("resource_root", Str(root)),
        ]
    }
}

/// A fresh seed in `0..2^31`, from the OS, as procgen's `random.SystemRandom().randint(0, 2**31 - 1)`.
pub fn random_seed() -> Result<i32, EnvError> {
    let mut bytes = [0u8; 4];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .map_err(|source| EnvError::Io {
            path: "/dev/urandom".into(),
            source,
        })?;
    Ok((u32::from_le_bytes(bytes) >> 1) as i32)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(toml_text: &str) -> Result<ProcgenOptions, String> {
        toml::from_str(toml_text).map_err(|e| e.to_string())
    }

    #[test]
    fn defaults_are_the_paper_train_task() {
        let o = parse("env_name = \"ninja\"").unwrap();
        assert_eq!(o, ProcgenOptions::train("ninja"));
        assert_eq!(
            (o.num_levels, o.start_level, o.distribution_mode),
            (200, 0, DistributionMode::Easy)
        );
        assert!(o.center_agent && o.use_backgrounds && !o.use_sequential_levels);
        assert_eq!(ProcgenOptions::test("ninja").num_levels, 0);
        o.validate().unwrap();
    }

    #[test]
    fn distribution_mode_reads_names_and_codes() {
        assert_eq!(
            parse("env_name = \"maze\"\ndistribution_mode = \"memory\"")
                .unwrap()
                .distribution_mode,
            DistributionMode::Memory
        );
        let from_json: ProcgenOptions =
            serde_json::from_str(r#"{"env_name": "maze", "distribution_mode": 1}"#).unwrap();
        assert_eq!(from_json.distribution_mode, DistributionMode::Hard);
        let err = parse("env_name = \"maze\"\ndistribution_mode = \"medium\"").unwrap_err();
        assert!(err.contains("medium") && err.contains("easy (0)"), "{err}");
        let err = serde_json::from_str::<ProcgenOptions>(
            r#"{"env_name": "maze", "distribution_mode": 3}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains('3'), "{err}");
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let err = parse("env_name = \"ninja\"\nnum_level = 5").unwrap_err();
        assert!(err.contains("num_level"), "{err}");
    }

    #[test]
    fn validation_names_the_field_and_value() {
        let check = |o: ProcgenOptions, field: &str, value: &str| {
            let err = o.validate().unwrap_err().to_string();
            assert!(err.contains(field) && err.contains(value), "{err}");
        };
        check(ProcgenOptions::train("pong"), "env_name", "pong");
        check(
            ProcgenOptions::train("climber,ninja"),
            "env_name",
            "climber,ninja",
        );
        check(
            ProcgenOptions {
                distribution_mode: DistributionMode::Extreme,
                ..ProcgenOptions::train("climber")
            },
            "distribution_mode",
            "extreme",
        );
        check(
            ProcgenOptions {
                start_level: u32::MAX,
                ..ProcgenOptions::train("climber")
            },
            "start_level",
            "4294967495",
        );
        check(
            ProcgenOptions {
                num_actions: 16,
                ..ProcgenOptions::train("climber")
            },
            "num_actions",
            "16",
        );
        check(
            ProcgenOptions {
                render_human: true,
                ..ProcgenOptions::train("climber")
            },
            "render_human",
            "true",
        );
        let ok = ProcgenOptions {
            distribution_mode: DistributionMode::Extreme,
            ..ProcgenOptions::train("dodgeball")
        };
        ok.validate().unwrap();
    }

    #[test]
    fn libenv_encoding_follows_the_spec() {
        let o = ProcgenOptions {
            rand_seed: Some(7),
            ..ProcgenOptions::train("fruitbot")
        };
        let list = o.to_libenv(7, Path::new("/x/assets"));
        let names: Vec<&str> = list.iter().map(|(n, _)| *n).collect();
        assert_eq!(names.len(), 17);
        assert_eq!(names[0], "env_name");
        assert_eq!(names[15], "distribution_mode");
        let get = |name: &str| list.iter().find(|(n, _)| *n == name).unwrap().1.clone();
        assert_eq!(get("env_name"), OptionValue::Str("fruitbot".into()));
        assert_eq!(get("num_levels"), OptionValue::Int(200));
        assert_eq!(get("rand_seed"), OptionValue::Int(7));
        assert_eq!(get("center_agent"), OptionValue::Bool(true));
        assert_eq!(get("resource_root"), OptionValue::Str("/x/assets/".into()));
        let explicit = ProcgenOptions {
            resource_root: Some("/y/".into()),
            ..o
        };
        let list = explicit.to_libenv(7, Path::new("/x/assets"));
        assert_eq!(list[16].1, OptionValue::Str("/y/".into()));
    }

    #[test]
    fn random_seeds_are_31_bit() {
        let seeds: Vec<i32> = (0..32).map(|_| random_seed().unwrap()).collect();
        assert!(seeds.iter().all(|&s| s >= 0));
        assert!(seeds.windows(2).any(|w| w[0] != w[1]), "{seeds:?}");
    }
}
