//! Crossing tasks and `CrossingEnv._gen_grid` of `gym_minigrid` 1.0.2 (SPEC §6.2).

use std::collections::VecDeque;
use std::fmt;

use serde::{Deserialize, Serialize};

use super::grid::{Cell, Grid};
use super::numpy_rng::Generator;
use crate::EnvError;

/// The obstacle a crossing env is built from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CrossingKind {
    /// `SimpleCrossing`: the rivers are walls.
    Simple,
    /// `LavaCrossing`: the rivers are lava, which ends the episode.
    Lava,
}

impl CrossingKind {
    fn obstacle(self) -> Cell {
        match self {
            CrossingKind::Simple => Cell::Wall,
            CrossingKind::Lava => Cell::Lava,
        }
    }

    fn gym_name(self) -> &'static str {
        match self {
            CrossingKind::Simple => "SimpleCrossing",
            CrossingKind::Lava => "LavaCrossing",
        }
    }
}

/// The smallest grid Minigrid's `Grid` accepts.
pub const MIN_SIZE: usize = 3;
/// The largest grid this port builds (a guard against absurd allocations;
/// Minigrid itself has no upper bound).
pub const MAX_SIZE: usize = 4095;

/// The agent's start, fixed by `CrossingEnv._gen_grid`.
pub const START_POS: [usize; 2] = [1, 1];
/// Facing east.
pub const START_DIR: u8 = 0;

/// One crossing layout: `CrossingEnv(size, num_crossings, obstacle)` reseeded
/// with `seed` before every reset, as mask-lrl's `ReseedWrapper` does.
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrossingTask {
    pub kind: CrossingKind,
    /// Grid width = height, odd, at least 3 (9 in MG10).
    pub size: usize,
    /// Number of rivers; values above the number of river slots (`size / 2 - 1`
    /// when positive) behave as that number, as Python's slicing does.
    pub num_crossings: usize,
    /// The seed passed to `env.seed()` before every reset.
    pub seed: u64,
}

impl CrossingTask {
    /// Parses a gym id such as `MiniGrid-SimpleCrossingS9N1-v0` (any odd size
    /// and any crossing count are accepted, as `CrossingEnv` accepts them).
    pub fn from_gym_id(gym_id: &str, seed: u64) -> Result<Self, EnvError> {
        let bad = |reason: &str| {
            EnvError::invalid(
                "gym_id",
                format!("{gym_id:?}"),
                format!("{reason}; expected MiniGrid-<Simple|Lava>CrossingS<size>N<n>-v0"),
            )
        };
        let body = gym_id
            .strip_prefix("MiniGrid-")
            .and_then(|s| s.strip_suffix("-v0"))
            .ok_or_else(|| bad("missing `MiniGrid-` prefix or `-v0` suffix"))?;
        let (kind, rest) = if let Some(rest) = body.strip_prefix("SimpleCrossingS") {
            (CrossingKind::Simple, rest)
        } else if let Some(rest) = body.strip_prefix("LavaCrossingS") {
            (CrossingKind::Lava, rest)
        } else {
            return Err(bad("not a SimpleCrossing or LavaCrossing env"));
        };
        let (size, n) = rest
            .split_once('N')
            .ok_or_else(|| bad("missing `N<n>`"))?;
        let number = |text: &str, what: &str| {
            if text.is_empty() || !text.bytes().all(|b| b.is_ascii_digit()) {
                return Err(bad(&format!("{what} `{text}` is not a decimal number")));
            }
            text.parse::<usize>()
                .map_err(|_| bad(&format!("{what} `{text}` is too large")))
        };
        let task = CrossingTask {
            kind,
            size: number(size, "size")?,
            num_crossings: number(n, "crossing count")?,
            seed,
        };
        task.validate()?;
        Ok(task)
    }

    /// The gym id this task corresponds to, e.g. `MiniGrid-LavaCrossingS9N2-v0`.
    pub fn gym_id(&self) -> String {
        format!(
            "MiniGrid-{}S{}N{}-v0",
            self.kind.gym_name(),
            self.size,
            self.num_crossings
        )
    }

    /// Checks the size (odd, within `MIN_SIZE..=MAX_SIZE`).
    pub fn validate(&self) -> Result<(), EnvError> {
        if self.size % 2 == 0 {
            return Err(EnvError::invalid(
                "size",
                self.size,
                "crossing grids must have an odd size",
            ));
        }
        if !(MIN_SIZE..=MAX_SIZE).contains(&self.size) {
            return Err(EnvError::invalid(
                "size",
                self.size,
                format!("must be within {MIN_SIZE}..={MAX_SIZE}"),
            ));
        }
        Ok(())
    }

    /// The episode length limit, `4 · size²`.
    pub fn max_steps(&self) -> u32 {
        (4 * self.size * self.size) as u32
    }

    /// Generates the layout exactly as `env.seed(seed); env.reset()` does.
    /// The task must be valid ([`CrossingTask::validate`]).
    pub fn generate(&self) -> Grid {
        generate(self.kind, self.size, self.num_crossings, self.seed)
    }
}

impl fmt::Display for CrossingTask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}@{}", self.gym_id(), self.seed)
    }
}

/// River orientation; `V` rivers are columns (constant x), `H` rivers rows.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Orientation {
    V,
    H,
}

/// `CrossingEnv._gen_grid` with a fresh `np_random = seeding.np_random(seed)`.
fn generate(kind: CrossingKind, size: usize, num_crossings: usize, seed: u64) -> Grid {
    use Orientation::{H, V};
    let mut rng = Generator::from_seed(seed);
    let mut grid = Grid::new(size, size);
    grid.wall_border();
    grid.set(size - 2, size - 2, Cell::Goal);

    let slots = (2..size.saturating_sub(2)).step_by(2);
    let mut rivers: Vec<(Orientation, usize)> = slots
        .clone()
        .map(|i| (V, i))
        .chain(slots.map(|j| (H, j)))
        .collect();
    rng.shuffle(&mut rivers);
    rivers.truncate(num_crossings);
    let sorted_positions = |o: Orientation| {
        let mut p: Vec<usize> = rivers
            .iter()
            .filter(|r| r.0 == o)
            .map(|r| r.1)
            .collect();
        p.sort_unstable();
        p
    };
    let rivers_v = sorted_positions(V);
    let rivers_h = sorted_positions(H);

    let obstacle = kind.obstacle();
    for &y in &rivers_h {
        for x in 1..size - 1 {
            grid.set(x, y, obstacle);
        }
    }
    for &x in &rivers_v {
        for y in 1..size - 1 {
            grid.set(x, y, obstacle);
        }
    }

    // Crossing a vertical river is a horizontal move and vice versa.
    let mut path: Vec<Orientation> = std::iter::repeat_n(H, rivers_v.len())
        .chain(std::iter::repeat_n(V, rivers_h.len()))
        .collect();
    rng.shuffle(&mut path);

    let limits = |rivers: &[usize]| {
        let mut l = Vec::with_capacity(rivers.len() + 2);
        l.push(0);
        l.extend_from_slice(rivers);
        l.push(size - 1);
        l
    };
    let limits_v = limits(&rivers_v);
    let limits_h = limits(&rivers_h);
    let (mut room_i, mut room_j) = (0, 0);
    // Rivers sit on even coordinates 2..=size-3 and the limits add 0 and
    // size-1, so every room between two limits is at least one cell wide.
    let pick = |rng: &mut Generator, lo: usize, hi: usize| {
        rng.choice_range(lo as i64 + 1, hi as i64)
            .expect("rooms between rivers are at least one cell wide") as usize
    };
    for direction in path {
        let (x, y) = match direction {
            H => {
                let x = limits_v[room_i + 1];
                let y = pick(&mut rng, limits_h[room_j], limits_h[room_j + 1]);
                room_i += 1;
                (x, y)
            }
            V => {
                let x = pick(&mut rng, limits_v[room_i], limits_v[room_i + 1]);
                let y = limits_h[room_j + 1];
                room_j += 1;
                (x, y)
            }
        };
        grid.set(x, y, Cell::Empty);
    }
    grid
}

/// Direction vectors `DIR_TO_VEC`: east, south, west, north.
pub const DIR_VEC: [[isize; 2]; 4] = [[1, 0], [0, 1], [-1, 0], [0, -1]];

/// A shortest action sequence (0 left, 1 right, 2 forward) that takes the agent
/// from `start`/`dir` onto the goal without touching lava, by BFS over
/// (position, direction); `None` when the goal cannot be reached.
pub fn shortest_solution(grid: &Grid, start: [usize; 2], dir: u8) -> Option<Vec<u8>> {
    let (w, h) = (grid.width(), grid.height());
    let index = |x: usize, y: usize, d: u8| (y * w + x) * 4 + d as usize;
    let mut parent: Vec<Option<(usize, u8)>> = vec![None; w * h * 4];
    let mut seen = vec![false; w * h * 4];
    let mut queue = VecDeque::new();
    let start_state = (start[0], start[1], dir % 4);
    seen[index(start_state.0, start_state.1, start_state.2)] = true;
    queue.push_back(start_state);
    while let Some((x, y, d)) = queue.pop_front() {
        let here = index(x, y, d);
        for action in 0..3u8 {
            let next = match action {
                0 => (x, y, (d + 3) % 4),
                1 => (x, y, (d + 1) % 4),
                _ => {
                    let v = DIR_VEC[d as usize];
                    let (nx, ny) = (x as isize + v[0], y as isize + v[1]);
                    match grid.get_or_wall(nx, ny) {
                        Cell::Wall | Cell::Lava => continue,
                        Cell::Goal => {
                            let mut actions = vec![2];
                            let mut at = here;
                            while let Some((prev, a)) = parent[at] {
                                actions.push(a);
                                at = prev;
                            }
                            actions.reverse();
                            return Some(actions);
                        }
                        Cell::Empty => (nx as usize, ny as usize, d),
                    }
                }
            };
            let i = index(next.0, next.1, next.2);
            if !seen[i] {
                seen[i] = true;
                parent[i] = Some((here, action));
                queue.push_back(next);
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ascii(grid: &Grid) -> Vec<String> {
        (0..grid.height())
            .map(|y| {
                (0..grid.width())
                    .map(|x| grid.get(x, y).unwrap().ascii())
                    .collect()
            })
            .collect()
    }

    #[test]
    fn parses_gym_ids() {
        let t = CrossingTask::from_gym_id("MiniGrid-LavaCrossingS11N5-v0", 3).unwrap();
        assert_eq!(
            t,
            CrossingTask {
                kind: CrossingKind::Lava,
                size: 11,
                num_crossings: 5,
                seed: 3
            }
        );
        assert_eq!(t.gym_id(), "MiniGrid-LavaCrossingS11N5-v0");
        assert_eq!(t.to_string(), "MiniGrid-LavaCrossingS11N5-v0@3");
        assert_eq!(t.max_steps(), 484);
    }

    #[test]
    fn rejects_bad_gym_ids_naming_the_value() {
        for id in [
            "SimpleCrossingS9N1-v0",
            "MiniGrid-SimpleCrossingS9N1-v1",
            "MiniGrid-DoorKeyS9N1-v0",
            "MiniGrid-SimpleCrossingS9-v0",
            "MiniGrid-SimpleCrossingSxN1-v0",
            "MiniGrid-SimpleCrossingS9N+1-v0",
            "MiniGrid-SimpleCrossingS9N99999999999999999999999-v0",
        ] {
            let e = CrossingTask::from_gym_id(id, 0).unwrap_err().to_string();
            assert!(e.contains("gym_id") && e.contains(id), "{e}");
        }
        for (id, size) in [
            ("MiniGrid-SimpleCrossingS8N1-v0", "8"),
            ("MiniGrid-SimpleCrossingS1N1-v0", "1"),
            ("MiniGrid-LavaCrossingS9999N1-v0", "9999"),
        ] {
            let e = CrossingTask::from_gym_id(id, 0).unwrap_err().to_string();
            assert!(e.contains("`size` = ") && e.contains(size), "{e}");
        }
    }

    #[test]
    fn serde_rejects_unknown_fields() {
        let ok: CrossingTask =
            serde_json::from_str(r#"{"kind":"lava","size":9,"num_crossings":2,"seed":861}"#)
                .unwrap();
        assert_eq!(ok.kind, CrossingKind::Lava);
        let err = serde_json::from_str::<CrossingTask>(
            r#"{"kind":"lava","size":9,"num_crossings":2,"seed":861,"extra":1}"#,
        );
        assert!(err.is_err());
    }

    /// The pictures of SPEC §6.2 for k = 2 (SN2/860) and k = 9 (LN2/861).
    #[test]
    fn reproduces_spec_pictures() {
        let s = CrossingTask::from_gym_id("MiniGrid-SimpleCrossingS9N2-v0", 860).unwrap();
        assert_eq!(
            ascii(&s.generate()),
            [
                "#########",
                "#.#.....#",
                "#.#######",
                "#.#.....#",
                "#.#.....#",
                "#.#.....#",
                "#.......#",
                "#.#....G#",
                "#########"
            ]
        );
        let l = CrossingTask::from_gym_id("MiniGrid-LavaCrossingS9N2-v0", 861).unwrap();
        assert_eq!(
            ascii(&l.generate()),
            [
                "#########",
                "#...~...#",
                "#...~...#",
                "#...~...#",
                "#...~...#",
                "#...~...#",
                "#~.~~~~~#",
                "#......G#",
                "#########"
            ]
        );
    }

    #[test]
    fn simple_and_lava_share_geometry() {
        for seed in [0, 1, 860, 12345] {
            let mut t = CrossingTask::from_gym_id("MiniGrid-SimpleCrossingS11N5-v0", seed).unwrap();
            let walls = t.generate().cells_of(Cell::Wall);
            t.kind = CrossingKind::Lava;
            let g = t.generate();
            let mut lava_or_wall = g.cells_of(Cell::Lava);
            lava_or_wall.extend(g.cells_of(Cell::Wall));
            lava_or_wall.sort_unstable();
            let mut walls = walls;
            walls.sort_unstable();
            assert_eq!(walls, lava_or_wall, "seed {seed}");
        }
    }

    #[test]
    fn spec_optimal_lengths() {
        // SPEC §6.2 table: L* for k = 0..9.
        let ids = [
            ("SimpleCrossingS9N1", 860, 14),
            ("SimpleCrossingS9N1", 861, 13),
            ("SimpleCrossingS9N2", 860, 15),
            ("SimpleCrossingS9N2", 861, 14),
            ("SimpleCrossingS9N3", 860, 13),
            ("SimpleCrossingS9N3", 861, 19),
            ("LavaCrossingS9N1", 860, 14),
            ("LavaCrossingS9N1", 861, 13),
            ("LavaCrossingS9N2", 860, 15),
            ("LavaCrossingS9N2", 861, 14),
        ];
        for (name, seed, len) in ids {
            let t = CrossingTask::from_gym_id(&format!("MiniGrid-{name}-v0"), seed).unwrap();
            let path = shortest_solution(&t.generate(), START_POS, START_DIR).unwrap();
            assert_eq!(path.len(), len, "{name}@{seed}");
        }
    }

    #[test]
    fn degenerate_sizes_generate() {
        // Size 3 has no river slot and the goal is the start cell; minigrid allows it.
        let t = CrossingTask::from_gym_id("MiniGrid-LavaCrossingS3N2-v0", 5).unwrap();
        let g = t.generate();
        assert_eq!(g.get(1, 1), Some(Cell::Goal));
        // N = 0 keeps the room empty.
        let t = CrossingTask::from_gym_id("MiniGrid-LavaCrossingS9N0-v0", 5).unwrap();
        assert!(t.generate().cells_of(Cell::Lava).is_empty());
    }
}
