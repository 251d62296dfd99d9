//! maze2d layouts, exactly D4RL's strings (`d4rl/pointmaze/maze_model.py`).
//!
//! Row index i of the string is the first coordinate (qpos x), character index j the second
//! (qpos y). `#` is a wall, `O` free, `G` the goal (also free).

use serde::{Deserialize, Serialize};

/// The mazes D4RL registers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MazeKind {
    /// 5×7 open room.
    Open,
    /// 5×5 U.
    Umaze,
    /// 8×8 medium maze.
    Medium,
    /// 9×12 large maze.
    Large,
    /// U with the goal moved (`maze2d-eval-umaze`).
    EvalUmaze,
    /// Medium with other walls and goal (`maze2d-eval-medium`).
    EvalMedium,
    /// Large with other walls and goal (`maze2d-eval-large`).
    EvalLarge,
}

impl MazeKind {
    /// D4RL's layout string, rows separated by `\`.
    pub fn layout_str(self) -> &'static str {
        match self {
            MazeKind::Open => "#######\\#OOOOO#\\#OOGOO#\\#OOOOO#\\#######",
            MazeKind::Umaze => "#####\\#GOO#\\###O#\\#OOO#\\#####",
            MazeKind::EvalUmaze => "#####\\#OOG#\\#O###\\#OOO#\\#####",
            MazeKind::Medium => "########\\#OO##OO#\\#OO#OOO#\\##OOO###\\#OO#OOO#\\#O#OO#O#\\#OOO#OG#\\########",
            MazeKind::EvalMedium => "########\\#OOOOOG#\\#O#O##O#\\#OOOO#O#\\###OO###\\#OOOOOO#\\#OO##OO#\\########",
            MazeKind::Large => concat!(
                "############\\#OOOO#OOOOO#\\#O##O#O#O#O#\\#OOOOOO#OOO#\\#O####O###O#\\",
                "#OO#O#OOOOO#\\##O#O#O#O###\\#OO#OOO#OGO#\\############"
            ),
            MazeKind::EvalLarge => concat!(
                "############\\#OO#OOO#OGO#\\##O###O#O#O#\\#OO#O#OOOOO#\\#O##O#OO##O#\\",
                "#OOOOOO#OOO#\\#O##O#O#O###\\#OOOO#OOOOO#\\############"
            ),
        }
    }

    /// The parsed layout.
    pub fn layout(self) -> Layout {
        Layout::parse(self.layout_str()).expect("built-in layouts are well formed")
    }
}

/// A parsed maze: wall grid, goal cell, and the cells a reset may start in.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    rows: usize,
    cols: usize,
    walls: Vec<bool>,
    goal: (usize, usize),
    reset_cells: Vec<(usize, usize)>,
}

impl Layout {
    /// Parses a D4RL layout string (rows split on `\`, `#`/`O`/`G`, exactly one `G`).
    pub fn parse(s: &str) -> Result<Layout, String> {
        let lines: Vec<&str> = s.split('\\').collect();
        let rows = lines.len();
        let cols = lines[0].len();
        let mut walls = Vec::with_capacity(rows * cols);
        let mut empty = Vec::new();
        let mut goal = None;
        for (i, line) in lines.iter().enumerate() {
            if line.len() != cols {
                return Err(format!("row {i} has {} cells, row 0 has {cols}", line.len()));
            }
            for (j, c) in line.chars().enumerate() {
                match c {
                    '#' => walls.push(true),
                    'O' => {
                        walls.push(false);
                        empty.push((i, j));
                    }
                    'G' => {
                        walls.push(false);
                        if goal.replace((i, j)).is_some() {
                            return Err("more than one goal cell `G`".into());
                        }
                    }
                    other => return Err(format!("unknown cell `{other}` at ({i},{j}); use `#`, `O` or `G`")),
                }
            }
        }
        let goal = goal.ok_or("no goal cell `G`")?;
        // D4RL: sorted empty cells, then the goal cells (`empty_and_goal_locations`).
        let mut reset_cells = empty;
        reset_cells.push(goal);
        Ok(Layout {
            rows,
            cols,
            walls,
            goal,
            reset_cells,
        })
    }

    /// Number of rows (extent along qpos x).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns (extent along qpos y).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Whether cell (i, j) is a wall; cells outside the grid are not.
    pub fn is_wall(&self, i: i64, j: i64) -> bool {
        i >= 0 && j >= 0 && (i as usize) < self.rows && (j as usize) < self.cols && self.walls[i as usize * self.cols + j as usize]
    }

    /// Whether (i, j) is inside the grid and free.
    pub fn is_free(&self, i: i64, j: i64) -> bool {
        i >= 0 && j >= 0 && (i as usize) < self.rows && (j as usize) < self.cols && !self.walls[i as usize * self.cols + j as usize]
    }

    /// The goal cell `G`.
    pub fn goal(&self) -> (usize, usize) {
        self.goal
    }

    /// The cells a reset (or a random target) is drawn from: every `O`, then `G`.
    pub fn reset_cells(&self) -> &[(usize, usize)] {
        &self.reset_cells
    }
}
