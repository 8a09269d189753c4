//! The agent's partial view: Minigrid's `gen_obs` with `agent_view_size = 7`
//! and `see_through_walls = False` (SPEC §6.2, "Observation").
//!
//! Instead of slicing the grid and rotating the slice `dir + 1` times, each view
//! cell is read straight from the grid: view cell `(i, j)` (column i, row j,
//! agent at `(3, 6)` looking toward `j = 0`) lies `6 − j` cells ahead of the
//! agent and `i − 3` cells to its right. This is the same mapping, without the
//! temporary grids, so the hot loop allocates nothing.

use super::crossing::DIR_VEC;
use super::grid::{Cell, Grid};

/// `agent_view_size`.
pub const VIEW: usize = 7;
/// The agent's cell in the view.
const AGENT: (usize, usize) = (VIEW / 2, VIEW - 1);

/// An encoded view, `obs[i][j][k]` (i = view column, j = view row, k = channel).
pub type View = [[[u8; 3]; VIEW]; VIEW];

/// The encoding of a cell the agent cannot see (`unseen`).
const UNSEEN: [u8; 3] = [0, 0, 0];

/// `gen_obs()["image"]` for an agent at `pos` facing `dir`.
pub fn observe(grid: &Grid, pos: [usize; 2], dir: u8) -> View {
    let forward = DIR_VEC[dir as usize % 4];
    let right = DIR_VEC[(dir as usize + 1) % 4];
    let (ax, ay) = (pos[0] as isize, pos[1] as isize);
    let mut cells = [[Cell::Empty; VIEW]; VIEW];
    for (i, column) in cells.iter_mut().enumerate() {
        let side = i as isize - AGENT.0 as isize;
        for (j, cell) in column.iter_mut().enumerate() {
            let ahead = AGENT.1 as isize - j as isize;
            let x = ax + forward[0] * ahead + right[0] * side;
            let y = ay + forward[1] * ahead + right[1] * side;
            *cell = grid.get_or_wall(x, y);
        }
    }
    let visible = process_vis(&cells);
    // The agent's own cell reads as empty (it carries nothing).
    cells[AGENT.0][AGENT.1] = Cell::Empty;
    let mut view = [[UNSEEN; VIEW]; VIEW];
    for i in 0..VIEW {
        for j in 0..VIEW {
            if visible[i][j] {
                view[i][j] = cells[i][j].encode();
            }
        }
    }
    view
}

/// `Grid.process_vis`: sight spreads from the agent row by row toward the far
/// end, sideways and diagonally forward, and stops at walls.
fn process_vis(cells: &[[Cell; VIEW]; VIEW]) -> [[bool; VIEW]; VIEW] {
    let mut mask = [[false; VIEW]; VIEW];
    mask[AGENT.0][AGENT.1] = true;
    for j in (0..VIEW).rev() {
        for i in 0..VIEW - 1 {
            if !mask[i][j] || !cells[i][j].see_behind() {
                continue;
            }
            mask[i + 1][j] = true;
            if j > 0 {
                mask[i + 1][j - 1] = true;
                mask[i][j - 1] = true;
            }
        }
        for i in (1..VIEW).rev() {
            if !mask[i][j] || !cells[i][j].see_behind() {
                continue;
            }
            mask[i - 1][j] = true;
            if j > 0 {
                mask[i - 1][j - 1] = true;
                mask[i][j - 1] = true;
            }
        }
    }
    mask
}

/// Writes `view` as the network sees it before normalisation: C order,
/// index `(i·7 + j)·3 + k`, raw encoding values.
#[inline]
pub fn write_flat(view: &View, obs: &mut [f32]) {
    assert_eq!(
        obs.len(),
        VIEW * VIEW * 3,
        "a crossing observation has 7·7·3 = 147 values"
    );
    for (out, v) in obs.iter_mut().zip(view.iter().flatten().flatten()) {
        *out = f32::from(*v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn open_room(size: usize) -> Grid {
        let mut g = Grid::new(size, size);
        g.wall_border();
        g
    }

    #[test]
    fn facing_a_wall_hides_what_is_behind_it() {
        let mut g = open_room(9);
        // A wall column right in front of an agent at (3, 4) facing east.
        for y in 1..8 {
            g.set(4, y, Cell::Wall);
        }
        let v = observe(&g, [3, 4], 0);
        assert_eq!(v[3][5], Cell::Wall.encode());
        // Two cells ahead is behind the wall: unseen.
        assert_eq!(v[3][4], UNSEEN);
        assert_eq!(v[3][6], Cell::Empty.encode());
    }

    #[test]
    fn lava_and_goal_do_not_block_sight() {
        let mut g = open_room(9);
        g.set(2, 4, Cell::Lava);
        g.set(2, 3, Cell::Goal);
        // Agent at (2, 5) facing north: lava one ahead, goal two ahead, floor beyond.
        let v = observe(&g, [2, 5], 3);
        assert_eq!(v[3][5], Cell::Lava.encode());
        assert_eq!(v[3][4], Cell::Goal.encode());
        assert_eq!(v[3][3], Cell::Empty.encode());
        // Left of the agent (west) is the border wall at x = 0, two cells away.
        assert_eq!(v[1][6], Cell::Wall.encode());
        // Beyond the border the view is unseen, not wall.
        assert_eq!(v[0][6], UNSEEN);
    }

    #[test]
    fn agent_cell_reads_empty_even_on_lava() {
        let mut g = open_room(9);
        g.set(4, 4, Cell::Lava);
        for dir in 0..4 {
            assert_eq!(observe(&g, [4, 4], dir)[3][6], Cell::Empty.encode());
        }
    }
}
