//! Minigrid SimpleCrossing / LavaCrossing, exactly as `gym_minigrid` 1.0.2 under
//! gym 0.24 behaves inside mask-lrl's MG10 tasks (SPEC §6.2).
//!
//! Each task is `ReseedWrapper(ImgObsWrapper(gym.make(id)), seeds=[seed])`:
//! the env is reseeded before every reset, so a task is one fixed layout. The
//! layout is generated once per task, with a numpy-compatible PCG64
//! ([`numpy_rng`]), and reused by every reset, which gives the same episodes as
//! regenerating it.
//!
//! Observations are the 7×7×3 encoded partial view, flattened in C order
//! (index `(i·7 + j)·3 + k`, i = view column, j = view row with 0 farthest),
//! with the raw encoding values (0..=10) that the original env returns. The
//! ÷10 of mask-lrl's `RescaleNormalizer(1/10)` belongs to the agent (SPEC §3.6),
//! not to the env.
//!
//! Episodes end on the goal (reward `1 − 0.9·steps/max_steps`), on lava
//! (reward 0) or after `max_steps = 4·size²` steps; gym_minigrid 1.0.2 reports
//! all three as `done`, and [`Step::truncated`] marks the time-out alone.

pub mod crossing;
pub mod grid;
pub mod numpy_rng;
pub mod vectors;
pub mod view;

pub use crossing::{CrossingKind, CrossingTask, shortest_solution};
pub use grid::{Cell, Grid};
pub use view::View;

use crate::render::Image;
use crate::{Action, ActionSpec, Env, EnvError, ObsSpec, Step};
use crossing::{DIR_VEC, START_DIR, START_POS};

/// Minigrid's action indices used by the crossing tasks.
pub mod actions {
    /// Turn counter-clockwise.
    pub const LEFT: usize = 0;
    /// Turn clockwise.
    pub const RIGHT: usize = 1;
    /// Move one cell ahead.
    pub const FORWARD: usize = 2;
}

/// What one step of a crossing env gives, at the precision the original uses.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CrossingStep {
    /// `1 − 0.9 · step_count / max_steps` on reaching the goal, else 0 (f64, as Python computes it).
    pub reward: f64,
    /// The agent entered the goal or lava.
    pub terminated: bool,
    /// `step_count >= max_steps` after this step (gym_minigrid 1.0.2 folds it into `done`).
    pub time_out: bool,
}

impl CrossingStep {
    /// gym_minigrid 1.0.2's `done`.
    pub fn done(&self) -> bool {
        self.terminated || self.time_out
    }
}

/// A set of crossing tasks behind one [`Env`]; [`Env::set_task`] picks the layout.
///
/// [`Env::seed`] has no effect: layouts are fixed by the task seeds and the
/// dynamics are deterministic, exactly as with mask-lrl's `ReseedWrapper`.
#[derive(Clone, Debug)]
pub struct Crossing {
    tasks: Vec<CrossingTask>,
    /// One generated layout per task.
    layouts: Vec<Grid>,
    obs_spec: ObsSpec,
    action_spec: ActionSpec,
    /// The task the next `reset` starts.
    selected_task: usize,
    /// The task of the current episode.
    episode_task: usize,
    agent_pos: [usize; 2],
    agent_dir: u8,
    step_count: u32,
}

impl Crossing {
    /// Builds the env and generates every task's layout. The env starts as if
    /// task 0 had just been reset.
    pub fn new(tasks: Vec<CrossingTask>) -> Result<Self, EnvError> {
        if tasks.is_empty() {
            return Err(EnvError::invalid(
                "tasks",
                "[]",
                "a crossing env needs at least one task",
            ));
        }
        for (k, t) in tasks.iter().enumerate() {
            t.validate().map_err(|e| match e {
                EnvError::InvalidConfig {
                    field,
                    value,
                    reason,
                } => EnvError::InvalidConfig {
                    field: format!("tasks[{k}].{field}"),
                    value,
                    reason,
                },
                other => other,
            })?;
        }
        let layouts = tasks.iter().map(CrossingTask::generate).collect();
        Ok(Crossing {
            tasks,
            layouts,
            obs_spec: ObsSpec {
                shape: vec![view::VIEW, view::VIEW, 3],
                low: 0.0,
                // OBJECT_TO_IDX's largest index; mask-lrl divides by 10.
                high: 10.0,
            },
            action_spec: ActionSpec::Discrete(3),
            selected_task: 0,
            episode_task: 0,
            agent_pos: START_POS,
            agent_dir: START_DIR,
            step_count: 0,
        })
    }

    /// The tasks, in index order.
    pub fn tasks(&self) -> &[CrossingTask] {
        &self.tasks
    }

    /// The layout of `task`, without the agent.
    pub fn layout(&self, task: usize) -> Option<&Grid> {
        self.layouts.get(task)
    }

    /// The agent's `[x, y]`.
    pub fn agent_pos(&self) -> [usize; 2] {
        self.agent_pos
    }

    /// 0 east, 1 south, 2 west, 3 north.
    pub fn agent_dir(&self) -> u8 {
        self.agent_dir
    }

    /// Steps taken in the current episode.
    pub fn step_count(&self) -> u32 {
        self.step_count
    }

    /// The encoded partial view of the current state, `view[i][j][k]`.
    pub fn view(&self) -> View {
        view::observe(
            &self.layouts[self.episode_task],
            self.agent_pos,
            self.agent_dir,
        )
    }

    /// A BFS-shortest action sequence from the start of `task` to its goal.
    pub fn optimal_actions(&self, task: usize) -> Option<Vec<u8>> {
        shortest_solution(self.layouts.get(task)?, START_POS, START_DIR)
    }

    /// Minigrid's `step(action)` for the current episode, writing the next
    /// observation into `obs`. Actions 3..=6 (pickup, drop, toggle, done) have no
    /// effect in a crossing env but still count as a step, as in Minigrid; any
    /// other index is treated the same way (Minigrid would raise).
    pub fn step_action(&mut self, action: usize, obs: &mut [f32]) -> CrossingStep {
        let grid = &self.layouts[self.episode_task];
        let max_steps = self.tasks[self.episode_task].max_steps();
        self.step_count = self.step_count.saturating_add(1);
        let mut out = CrossingStep::default();
        match action {
            actions::LEFT => self.agent_dir = (self.agent_dir + 3) % 4,
            actions::RIGHT => self.agent_dir = (self.agent_dir + 1) % 4,
            actions::FORWARD => {
                let v = DIR_VEC[self.agent_dir as usize];
                let x = self.agent_pos[0] as isize + v[0];
                let y = self.agent_pos[1] as isize + v[1];
                let ahead = grid.get_or_wall(x, y);
                if ahead.can_enter() {
                    self.agent_pos = [x as usize, y as usize];
                }
                match ahead {
                    Cell::Goal => {
                        out.terminated = true;
                        out.reward =
                            1.0 - 0.9 * (f64::from(self.step_count) / f64::from(max_steps));
                    }
                    Cell::Lava => out.terminated = true,
                    Cell::Empty | Cell::Wall => {}
                }
            }
            _ => {}
        }
        out.time_out = self.step_count >= max_steps;
        view::write_obs(grid, self.agent_pos, self.agent_dir, obs);
        out
    }

    /// The full grid as text: `#` wall, `~` lava, `G` goal, `.` empty and the
    /// agent as `>`, `v`, `<`, `^` (east, south, west, north); one line per row y.
    pub fn ascii_rows(&self) -> Vec<String> {
        let grid = &self.layouts[self.episode_task];
        (0..grid.height())
            .map(|y| {
                (0..grid.width())
                    .map(|x| {
                        if [x, y] == self.agent_pos {
                            ['>', 'v', '<', '^'][self.agent_dir as usize]
                        } else {
                            grid.get(x, y).map_or('?', Cell::ascii)
                        }
                    })
                    .collect()
            })
            .collect()
    }
}

/// Side of one grid cell in [`Env::render_rgb`] pictures, in pixels.
pub const TILE_PIXELS: usize = 8;

fn tile_colour(cell: Cell) -> [u8; 3] {
    // Minigrid's colours: grey walls, green goal, orange lava, black floor.
    match cell {
        Cell::Empty => [0, 0, 0],
        Cell::Wall => [100, 100, 100],
        Cell::Goal => [0, 255, 0],
        Cell::Lava => [255, 128, 0],
    }
}

/// Whether pixel `(u, v)` of a tile lies in the agent's triangle pointing `dir`.
fn in_agent_triangle(u: usize, v: usize, dir: u8) -> bool {
    let t = TILE_PIXELS as f32;
    let (cu, cv) = ((u as f32 + 0.5) / t, (v as f32 + 0.5) / t);
    // Coordinates in the frame where the triangle points east (+u).
    let (along, across) = match dir {
        0 => (cu, cv),
        1 => (cv, cu),
        2 => (1.0 - cu, cv),
        _ => (1.0 - cv, cu),
    };
    let along = (along - 0.1) / 0.8;
    (0.0..=1.0).contains(&along) && (across - 0.5).abs() <= 0.4 * (1.0 - along)
}

impl Env for Crossing {
    fn obs_spec(&self) -> &ObsSpec {
        &self.obs_spec
    }

    fn action_spec(&self) -> &ActionSpec {
        &self.action_spec
    }

    fn num_tasks(&self) -> usize {
        self.tasks.len()
    }

    fn task_name(&self, task: usize) -> String {
        self.tasks
            .get(task)
            .map_or_else(|| format!("task{task}"), CrossingTask::to_string)
    }

    fn set_task(&mut self, task: usize) -> Result<(), EnvError> {
        if task >= self.tasks.len() {
            return Err(EnvError::TaskOutOfRange {
                env: "minigrid crossing".to_owned(),
                task,
                num_tasks: self.tasks.len(),
            });
        }
        self.selected_task = task;
        Ok(())
    }

    fn task(&self) -> usize {
        self.selected_task
    }

    /// The first action of a shortest path (over position and direction) to the goal.
    fn expert_action(&self) -> Option<usize> {
        crossing::shortest_solution(
            &self.layouts[self.episode_task],
            self.agent_pos,
            self.agent_dir,
        )
        .and_then(|path| path.first().map(|&a| usize::from(a)))
    }

    /// No effect: every reset reseeds with the task's own seed (`ReseedWrapper`).
    fn seed(&mut self, _seed: u64) {}

    fn reset(&mut self, obs: &mut [f32]) {
        self.episode_task = self.selected_task;
        self.agent_pos = START_POS;
        self.agent_dir = START_DIR;
        self.step_count = 0;
        view::write_obs(
            &self.layouts[self.episode_task],
            self.agent_pos,
            self.agent_dir,
            obs,
        );
    }

    fn step(&mut self, action: Action<'_>, obs: &mut [f32]) -> Step {
        // A continuous action means nothing here; like an unknown index it only
        // spends a step.
        let index = match action {
            Action::Discrete(a) => a,
            Action::Continuous(_) => usize::MAX,
        };
        let s = self.step_action(index, obs);
        Step {
            reward: s.reward as f32,
            done: s.done(),
            truncated: s.time_out && !s.terminated,
            success: false,
        }
    }

    fn render_ascii(&self) -> String {
        let mut text = format!(
            "{} step {}/{}\n",
            self.tasks[self.episode_task],
            self.step_count,
            self.tasks[self.episode_task].max_steps()
        );
        for row in self.ascii_rows() {
            text.push_str(&row);
            text.push('\n');
        }
        text
    }

    fn render_rgb(&self) -> Image {
        let grid = &self.layouts[self.episode_task];
        let mut img = Image::new(grid.width() * TILE_PIXELS, grid.height() * TILE_PIXELS);
        for y in 0..grid.height() {
            for x in 0..grid.width() {
                let base = tile_colour(grid.get(x, y).unwrap_or(Cell::Wall));
                let agent_here = [x, y] == self.agent_pos;
                for v in 0..TILE_PIXELS {
                    for u in 0..TILE_PIXELS {
                        // A thin grid line, as Minigrid draws tiles.
                        let line = u == 0 || v == 0;
                        let px = if agent_here && in_agent_triangle(u, v, self.agent_dir) {
                            [255, 0, 0]
                        } else if line {
                            base.map(|c| c / 2 + 25)
                        } else {
                            base
                        };
                        img.set(y * TILE_PIXELS + v, x * TILE_PIXELS + u, px);
                    }
                }
            }
        }
        img
    }
}

#[cfg(test)]
mod tests;
