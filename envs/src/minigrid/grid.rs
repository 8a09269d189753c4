//! The Minigrid world grid, restricted to the objects a crossing env contains.

/// One grid cell. Crossing envs only ever hold these four kinds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Cell {
    /// `None` in Minigrid.
    Empty,
    Wall,
    Lava,
    Goal,
}

impl Cell {
    /// Minigrid's `encode()`: `[OBJECT_TO_IDX, COLOR_TO_IDX, state]`.
    pub const fn encode(self) -> [u8; 3] {
        match self {
            Cell::Empty => [1, 0, 0],
            Cell::Wall => [2, 5, 0],
            Cell::Goal => [8, 1, 0],
            Cell::Lava => [9, 0, 0],
        }
    }

    /// Whether the agent may enter the cell (`None or can_overlap()`).
    pub const fn can_enter(self) -> bool {
        !matches!(self, Cell::Wall)
    }

    /// Whether sight passes through the cell (`see_behind()`; walls block it).
    pub const fn see_behind(self) -> bool {
        !matches!(self, Cell::Wall)
    }

    /// The character used in the ASCII pictures of SPEC §6.2.
    pub const fn ascii(self) -> char {
        match self {
            Cell::Empty => '.',
            Cell::Wall => '#',
            Cell::Lava => '~',
            Cell::Goal => 'G',
        }
    }
}

/// A `width × height` grid, indexed `(x, y)` with x the column and y the row
/// (0 at the top), as Minigrid's `Grid`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Grid {
    width: usize,
    height: usize,
    /// Row-major: `cells[y * width + x]`.
    cells: Vec<Cell>,
}

impl Grid {
    /// An empty grid.
    pub fn new(width: usize, height: usize) -> Self {
        Grid {
            width,
            height,
            cells: vec![Cell::Empty; width * height],
        }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// The cell at `(x, y)`; `None` outside the grid.
    pub fn get(&self, x: usize, y: usize) -> Option<Cell> {
        (x < self.width && y < self.height).then(|| self.cells[y * self.width + x])
    }

    /// The cell at `(x, y)`, with cells outside the grid seen as walls, as
    /// Minigrid's `Grid.slice` fills them.
    #[inline]
    pub fn get_or_wall(&self, x: isize, y: isize) -> Cell {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            self.cells[y as usize * self.width + x as usize]
        } else {
            Cell::Wall
        }
    }

    /// Sets `(x, y)`; the caller guarantees it is inside the grid.
    pub(crate) fn set(&mut self, x: usize, y: usize, cell: Cell) {
        assert!(x < self.width && y < self.height, "({x}, {y}) outside the grid");
        self.cells[y * self.width + x] = cell;
    }

    /// `wall_rect(0, 0, width, height)`: walls all around the border.
    pub(crate) fn wall_border(&mut self) {
        for x in 0..self.width {
            self.set(x, 0, Cell::Wall);
            self.set(x, self.height - 1, Cell::Wall);
        }
        for y in 0..self.height {
            self.set(0, y, Cell::Wall);
            self.set(self.width - 1, y, Cell::Wall);
        }
    }

    /// The `[x, y]` of every cell of `kind`, in x-major order.
    pub fn cells_of(&self, kind: Cell) -> Vec<[usize; 2]> {
        let mut out = Vec::new();
        for x in 0..self.width {
            for y in 0..self.height {
                if self.cells[y * self.width + x] == kind {
                    out.push([x, y]);
                }
            }
        }
        out
    }

    /// Minigrid's `Grid.encode()` without a mask: `grid[x][y] = [type, colour, state]`.
    pub fn encode(&self) -> Vec<Vec<[u8; 3]>> {
        (0..self.width)
            .map(|x| {
                (0..self.height)
                    .map(|y| self.cells[y * self.width + x].encode())
                    .collect()
            })
            .collect()
    }
}
