//! Zero123++'s output: one 640×960 image per input frame, a grid of 2 columns × 3 rows of
//! 320² views at azimuths 30°, 90°, …, 330° relative to the input (row-major), the
//! elevation alternating between the version's two values, on a plain grey background.

use image::RgbaImage;

use crate::mask::{self, Cleanup, Mask};
use crate::InputError;

pub const GRID_WIDTH: u32 = 640;
pub const GRID_HEIGHT: u32 = 960;
pub const TILE: u32 = 320;

/// The two released Zero123++ models.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Version {
    V1_1,
    V1_2,
}

impl Version {
    pub fn parse(s: &str) -> Option<Version> {
        match s {
            "1.1" => Some(Version::V1_1),
            "1.2" => Some(Version::V1_2),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Version::V1_1 => "1.1",
            Version::V1_2 => "1.2",
        }
    }

    /// The elevations of the odd and even tiles (degrees): v1.1 30°/−20° relative to
    /// the input, v1.2 20°/−10° absolute.
    pub fn elevations(self) -> (f32, f32) {
        match self {
            Version::V1_1 => (30.0, -20.0),
            Version::V1_2 => (20.0, -10.0),
        }
    }

    /// The field of view of the generated views (degrees): v1.2 renders with a fixed
    /// 30°; v1.1 keeps Zero-1-to-3's training renders' 49.1°.
    pub fn fov_deg(self) -> f32 {
        match self {
            Version::V1_1 => 49.1,
            Version::V1_2 => 30.0,
        }
    }

    /// The six views' (azimuth, elevation), in the grid's row-major order.
    pub fn views(self) -> [(f32, f32); 6] {
        let (up, down) = self.elevations();
        std::array::from_fn(|i| (30.0 + 60.0 * i as f32, if i % 2 == 0 { up } else { down }))
    }
}

/// The six tiles of a grid, row-major, each with its mask from the grid's plain
/// background in its alpha channel.
pub fn split(grid: &RgbaImage, path: &std::path::Path) -> Result<[RgbaImage; 6], InputError> {
    if grid.dimensions() != (GRID_WIDTH, GRID_HEIGHT) {
        return Err(InputError::new(
            path,
            format!(
                "{}x{}: a Zero123++ grid is {GRID_WIDTH}x{GRID_HEIGHT} (2 columns × 3 rows of {TILE}²)",
                grid.width(),
                grid.height()
            ),
        ));
    }
    let tiles: [RgbaImage; 6] = std::array::from_fn(|i| {
        let (col, row) = (i as u32 % 2, i as u32 / 2);
        image::imageops::crop_imm(grid, col * TILE, row * TILE, TILE, TILE).to_image()
    });
    let background = mask::plain_background(tiles.iter());
    let masks: Vec<Mask> = tiles.iter().map(|t| background.mask(t)).collect();
    let masks = mask::clean_clip(&masks, Cleanup::default());
    let mut out = tiles;
    for (i, (tile, m)) in out.iter_mut().zip(&masks).enumerate() {
        if m.coverage() < 1e-3 {
            return Err(InputError::new(
                path,
                format!(
                    "tile {i} (row {}, column {}) shows no object on the background",
                    i / 2,
                    i % 2
                ),
            ));
        }
        for (p, &a) in tile.pixels_mut().zip(&m.data) {
            p[3] = (a * 255.0).round() as u8;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_come_out_in_view_order() {
        // Each tile a grey field with a square whose colour encodes its index.
        let grid = RgbaImage::from_fn(GRID_WIDTH, GRID_HEIGHT, |x, y| {
            let i = (y / TILE) * 2 + x / TILE;
            let (u, v) = (x % TILE, y % TILE);
            if (100..220).contains(&u) && (100..220).contains(&v) {
                image::Rgba([(40 * i) as u8, 255 - (40 * i) as u8, 20, 255])
            } else {
                image::Rgba([128, 128, 128, 255])
            }
        });
        let tiles = split(&grid, std::path::Path::new("grid.png")).unwrap();
        for (i, t) in tiles.iter().enumerate() {
            assert_eq!(t.get_pixel(160, 160)[0], (40 * i) as u8, "tile {i}");
            assert_eq!(t.get_pixel(160, 160)[3], 255);
            assert_eq!(t.get_pixel(10, 10)[3], 0);
        }
        let views = Version::V1_2.views();
        assert_eq!(views[0], (30.0, 20.0));
        assert_eq!(views[3], (210.0, -10.0));
        assert_eq!(Version::V1_1.views()[5], (330.0, -20.0));
        let err = split(&RgbaImage::new(320, 320), std::path::Path::new("g.png")).unwrap_err();
        assert!(err.to_string().contains("640x960"), "{err}");
    }
}
