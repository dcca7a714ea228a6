//! The simulation domain: unbounded, or an axis-aligned box `[0, Lx] x [0, Ly] x [0, Lz]` whose
//! axes are each either closed by two planar walls or periodic.

use crate::error::{check, Error, Result};
use crate::vec3::Vec3;

/// One planar wall of the box: `axis` (0 = x, 1 = y, 2 = z) and side (lower wall at 0 or upper
/// wall at L). Its inward normal is `+e_axis` for the lower wall and `-e_axis` for the upper one.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
pub struct Wall {
    pub axis: u8,
    pub upper: bool,
}

impl Wall {
    /// Index 0..6 (`2 axis + upper`), used as the wall's body id.
    #[inline]
    pub fn index(self) -> u8 {
        2 * self.axis + self.upper as u8
    }
    pub fn from_index(index: u8) -> Wall {
        Wall {
            axis: index / 2,
            upper: index % 2 == 1,
        }
    }
    /// Surface gap [m] between a sphere at `x` [m] of radius `r` [m] and this wall of a box with
    /// edges `lengths` [m]; negative when they overlap.
    #[inline]
    pub fn gap(self, x: Vec3, r: f64, lengths: Vec3) -> f64 {
        let a = self.axis as usize;
        if self.upper {
            lengths[a] - x[a] - r
        } else {
            x[a] - r
        }
    }

    /// Unit contact normal from a particle towards this wall (minus the inward normal).
    #[inline]
    pub fn normal(self) -> Vec3 {
        let mut n = [0.0; 3];
        n[self.axis as usize] = if self.upper { 1.0 } else { -1.0 };
        n
    }

    pub fn name(self) -> &'static str {
        [
            "x_lower", "x_upper", "y_lower", "y_upper", "z_lower", "z_upper",
        ][self.index() as usize]
    }
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Domain {
    /// Box edge lengths [m]; `None` = unbounded space.
    pub lengths: Option<Vec3>,
    /// Periodicity of each axis; a non-periodic axis of a box is closed by two walls.
    pub periodic: [bool; 3],
}

impl Domain {
    pub fn unbounded() -> Self {
        Domain {
            lengths: None,
            periodic: [false; 3],
        }
    }

    pub fn new(lengths: Option<Vec3>, periodic: [bool; 3]) -> Result<Self> {
        match lengths {
            Some(l) => {
                for (k, name) in ["box[0]", "box[1]", "box[2]"].iter().enumerate() {
                    check(name, l[k]).positive("m")?;
                }
            }
            None => {
                if periodic.iter().any(|&p| p) {
                    return Err(Error::config(
                        "periodic",
                        format!("{periodic:?}"),
                        "a periodic axis needs a box; give box=(Lx, Ly, Lz)",
                    ));
                }
            }
        }
        Ok(Domain { lengths, periodic })
    }

    /// Walls of the box: two per non-periodic axis, none when unbounded.
    pub fn walls(&self) -> Vec<Wall> {
        let mut w = Vec::new();
        if self.lengths.is_some() {
            for axis in 0..3u8 {
                if !self.periodic[axis as usize] {
                    w.push(Wall { axis, upper: false });
                    w.push(Wall { axis, upper: true });
                }
            }
        }
        w
    }

    /// Whether axis `k` is closed by walls.
    #[inline]
    pub fn walled(&self, k: usize) -> bool {
        self.lengths.is_some() && !self.periodic[k]
    }

    /// Box volume [m^3], if bounded.
    pub fn volume(&self) -> Option<f64> {
        self.lengths.map(|l| l[0] * l[1] * l[2])
    }

    /// The 27 periodic image shifts [m], indexed by [`image_code`].
    pub fn image_shifts(&self) -> [Vec3; 27] {
        let l = self.lengths.unwrap_or([0.0; 3]);
        let mut out = [[0.0; 3]; 27];
        for (code, s) in out.iter_mut().enumerate() {
            let o = image_offsets(code as u8);
            for k in 0..3 {
                s[k] = o[k] as f64 * l[k];
            }
        }
        out
    }
}

/// Code 0..27 of an image offset `(sx, sy, sz)`, each in {-1, 0, 1}; 13 is the identity.
#[inline]
pub fn image_code(o: [i32; 3]) -> u8 {
    ((o[0] + 1) + 3 * (o[1] + 1) + 9 * (o[2] + 1)) as u8
}

#[inline]
pub fn image_offsets(code: u8) -> [i32; 3] {
    let c = code as i32;
    [c % 3 - 1, (c / 3) % 3 - 1, c / 9 - 1]
}

pub const IDENTITY_IMAGE: u8 = 13;

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn image_code_round_trip() {
        for c in 0..27u8 {
            assert_eq!(image_code(image_offsets(c)), c);
        }
        assert_eq!(image_code([0, 0, 0]), IDENTITY_IMAGE);
    }
}
