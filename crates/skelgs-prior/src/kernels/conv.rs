//! The CPU convolution of the VAE encoder, forward and input gradient: tiles of output
//! rows, each an im2col block (filled row by row with contiguous copies) times the
//! kernel in one GEMM written straight into the NCHW output. candle's own CPU
//! convolution gathers its im2col tiles element by element and spends more time there
//! than in the GEMM. The input gradient is the adjoint: the transposed kernel times the
//! gradient, per tile, added back onto the input pixels the taps read (col2im).

use gemm::Parallelism;
use rayon::prelude::*;

use super::Element;

/// Output pixels per tile: large enough for an efficient GEMM, small enough that the
/// im2col block stays in cache and there are tiles for every thread.
const TILE_PIXELS: usize = 1024;

/// Below this many tiles per thread, the output channels are split instead (blocks of
/// output channels per thread, a few so that uneven blocks still even out, and the
/// fewest channels a block takes).
const MIN_TILES_PER_THREAD: usize = 4;
const BLOCKS_PER_THREAD: usize = 4;
const MIN_BLOCK_ROWS: usize = 32;

/// One image's convolution: `[c_in, h, w]` by a square `[c_out, c_in, k, k]` kernel with
/// zero padding (`padding` on every side, and `pad_end` more after the last row and
/// column: diffusers' downsamplers pad only there), a stride and a dilation (taps
/// `dilation` pixels apart).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub c_out: usize,
    pub k: usize,
    pub padding: usize,
    pub pad_end: usize,
    pub stride: usize,
    pub dilation: usize,
}

impl ConvShape {
    /// The input pixels one output pixel sees along an axis.
    pub fn span(&self) -> usize {
        self.dilation * (self.k - 1) + 1
    }

    pub fn out_h(&self) -> usize {
        (self.h + 2 * self.padding + self.pad_end - self.span()) / self.stride + 1
    }

    pub fn out_w(&self) -> usize {
        (self.w + 2 * self.padding + self.pad_end - self.span()) / self.stride + 1
    }
}

/// A raw pointer handed to the tiles, which write disjoint columns of the output.
struct SharedOut<T>(*mut T);
unsafe impl<T: Send> Send for SharedOut<T> {}
unsafe impl<T: Send> Sync for SharedOut<T> {}

impl<T> SharedOut<T> {
    fn at(&self, offset: usize) -> *mut T {
        // SAFETY: callers stay inside the output buffer.
        unsafe { self.0.add(offset) }
    }
}

/// The im2col block of output rows `y0..y1` of images `first .. first + count` of the
/// batch `input`, side by side: row `(ci·k + ky)·k + kx` holds the input seen by kernel
/// tap `(ci, ky, kx)` at each output pixel of the tile, image after image. Filled one
/// input channel (`k²` rows of `col`) at a time, in parallel when `parallel`.
#[allow(clippy::too_many_arguments)]
fn fill_columns<T: Element>(
    input: &[T],
    s: &ConvShape,
    first: usize,
    count: usize,
    y0: usize,
    y1: usize,
    col: &mut [T],
    parallel: bool,
) {
    let n = (y1 - y0) * s.out_w();
    let (plane, image) = (s.h * s.w, s.c_in * s.h * s.w);
    let fill = |(ci, rows): (usize, &mut [T])| {
        for j in 0..count {
            let at = (first + j) * image + ci * plane;
            let plane = &input[at..at + plane];
            skelgs_core::simd!(fill_channel(plane, s, y0, y1, rows, count * n, j * n));
        }
    };
    let per_channel = s.k * s.k * count * n;
    if parallel {
        col.par_chunks_exact_mut(per_channel)
            .enumerate()
            .for_each(fill);
    } else {
        col.chunks_exact_mut(per_channel).enumerate().for_each(fill);
    }
}

/// One input channel's `k²` im2col rows (`plane` is `[h, w]`): row `r` of the tile's
/// `(y1 − y0)·w_out` values at `rows[r·ld + offset ..]`.
#[inline(always)]
fn fill_channel<T: Element>(
    plane: &[T],
    s: &ConvShape,
    y0: usize,
    y1: usize,
    rows: &mut [T],
    ld: usize,
    offset: usize,
) {
    let w_out = s.out_w();
    let p = s.padding as isize;
    for ky in 0..s.k {
        for kx in 0..s.k {
            let row = &mut rows[(ky * s.k + kx) * ld + offset..];
            for (j, y) in (y0..y1).enumerate() {
                let dst = &mut row[j * w_out..(j + 1) * w_out];
                let iy = (y * s.stride + ky * s.dilation) as isize - p;
                if iy < 0 || iy >= s.h as isize {
                    dst.fill(T::ZERO);
                    continue;
                }
                let src = &plane[iy as usize * s.w..(iy as usize + 1) * s.w];
                let shift = (kx * s.dilation) as isize - p;
                if s.stride == 1 {
                    // Output x reads input x + shift: one contiguous run, zeros outside.
                    let lo = (-shift).clamp(0, w_out as isize) as usize;
                    let hi = (s.w as isize - shift).clamp(lo as isize, w_out as isize) as usize;
                    dst[..lo].fill(T::ZERO);
                    dst[lo..hi].copy_from_slice(
                        &src[(lo as isize + shift) as usize..(hi as isize + shift) as usize],
                    );
                    dst[hi..].fill(T::ZERO);
                } else {
                    for (x, d) in dst.iter_mut().enumerate() {
                        let ix = (x * s.stride) as isize + shift;
                        *d = if ix >= 0 && ix < s.w as isize {
                            src[ix as usize]
                        } else {
                            T::ZERO
                        };
                    }
                }
            }
        }
    }
}

/// Output rows per tile where a batch is split into tiles of rows: at most
/// [`TILE_PIXELS`] pixels, and few enough that every thread gets
/// [`MIN_TILES_PER_THREAD`].
fn rows_per_tile(batch: usize, h_out: usize, w_out: usize) -> usize {
    let threads = rayon::current_num_threads();
    (batch * h_out / (MIN_TILES_PER_THREAD * threads)).clamp(1, (TILE_PIXELS / w_out).max(1))
}

/// The GEMM's right-hand side (and its row stride) for output rows `y0..y1` of images
/// `first .. first + count`: the input itself for a 1×1 stride-1 convolution (`direct`)
/// of one image, otherwise their im2col block, filled into `col`.
#[allow(clippy::too_many_arguments)]
fn right_hand_side<'a, T: Element>(
    input: &'a [T],
    s: &ConvShape,
    direct: bool,
    first: usize,
    count: usize,
    (y0, y1): (usize, usize),
    col: &'a mut Vec<T>,
    parallel: bool,
) -> (&'a [T], usize) {
    let w_out = s.out_w();
    if direct && count == 1 {
        return (&input[first * s.c_in * s.h * s.w + y0 * w_out..], s.h * s.w);
    }
    let ld = count * (y1 - y0) * w_out;
    col.resize(s.c_in * s.k * s.k * ld, T::ZERO);
    fill_columns(input, s, first, count, y0, y1, col, parallel);
    (&col[..], ld)
}

/// `conv(input, kernel) + bias` for one image: `[c_in, h, w]` → `[c_out, h_out, w_out]`.
pub fn conv2d<T: Element>(input: &[T], kernel: &[T], bias: Option<&[T]>, s: &ConvShape) -> Vec<T> {
    let mut out = vec![T::ZERO; s.c_out * s.out_h() * s.out_w()];
    conv2d_into(input, 1, kernel, bias, s, &mut out);
    out
}

/// `dst = kernel rows m0 .. m0 + m × rhs` (`depth` × `n`, row stride `rhs_rs`), into a
/// buffer of row stride `dst_rs`, added to what `dst` holds when `accumulate`.
///
/// # Safety
/// `dst` must be valid for `m` rows of `n` values at stride `dst_rs` that no other
/// thread touches meanwhile.
#[allow(clippy::too_many_arguments)]
unsafe fn product<T: Element>(
    kernel: &[T],
    depth: usize,
    (m0, m): (usize, usize),
    rhs: &[T],
    rhs_rs: usize,
    n: usize,
    dst: *mut T,
    dst_rs: usize,
    accumulate: bool,
) {
    assert!((m0 + m) * depth <= kernel.len(), "kernel rows");
    assert!((depth - 1) * rhs_rs + n <= rhs.len(), "right-hand side");
    // SAFETY: both operands are read in bounds (above); the caller vouches for `dst`.
    unsafe {
        gemm::gemm(
            m,
            n,
            depth,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            kernel.as_ptr().add(m0 * depth),
            1,
            depth as isize,
            rhs.as_ptr(),
            1,
            rhs_rs as isize,
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// [`conv2d`] of `batch` images (`[batch, c_in, h, w]`) written into `out`
/// (`[batch, c_out, h_out, w_out]`; overwritten).
///
/// The work is split one of two ways, by which GEMM operand is larger (the smaller one
/// is what each piece repacks):
/// - where the im2col columns outweigh the kernel (`batch · pixels ≥ c_out`: the VAE
///   encoder, the UNet's 32² level), into tiles of output rows, one product per tile,
///   small enough that every thread has several;
/// - where a deep kernel meets few pixels (the UNet's 16², 8² and 4² levels), by output
///   channels into blocks over the threads, each tile's columns filled once, in
///   parallel over input channels, and a batch of one-tile images side by side as one
///   operand, so that the kernel is packed once per block for all of them. One piece
///   per image there would leave threads idle and repack the whole kernel for every
///   image, which costs as much as the arithmetic.
pub fn conv2d_into<T: Element>(
    input: &[T],
    batch: usize,
    kernel: &[T],
    bias: Option<&[T]>,
    s: &ConvShape,
    out: &mut [T],
) {
    let (h_out, w_out) = (s.out_h(), s.out_w());
    let (image, pixels) = (s.c_in * s.h * s.w, h_out * w_out);
    let depth = s.c_in * s.k * s.k;
    assert_eq!(input.len(), batch * image, "input size");
    assert_eq!(kernel.len(), s.c_out * depth, "kernel size");
    assert_eq!(out.len(), batch * s.c_out * pixels, "output size");
    if let Some(bias) = bias {
        for (row, &b) in out.chunks_exact_mut(pixels).zip(bias.iter().cycle()) {
            row.fill(b);
        }
    }
    // A 1×1 stride-1 convolution of one image is a plain matrix product with it.
    let direct = s.k == 1 && s.stride == 1 && s.padding == 0 && s.pad_end == 0;
    let threads = rayon::current_num_threads();
    // The columns are depth × batch·pixels, the kernel c_out × depth.
    let columns_outweigh = batch * pixels >= s.c_out;
    let rows_per_tile = if columns_outweigh {
        rows_per_tile(batch, h_out, w_out)
    } else {
        (TILE_PIXELS / w_out).max(1)
    };
    let tiles = h_out.div_ceil(rows_per_tile);
    let tile_rows = |tile: usize| {
        let y0 = tile * rows_per_tile;
        (y0, (y0 + rows_per_tile).min(h_out))
    };
    let shared = SharedOut(out.as_mut_ptr());
    let shared = &shared;
    // Output channels m0 .. m0 + m of image b at output rows y0..y1, written straight
    // into `out` (onto the bias, when there is one).
    let write = |b: usize, (y0, y1): (usize, usize), (m0, m), (rhs, rhs_rs): (&[T], usize)| {
        let n = (y1 - y0) * w_out;
        // SAFETY: callers give each (image, rows, channels) piece to one thread only.
        unsafe {
            let dst = shared.at((b * s.c_out + m0) * pixels + y0 * w_out);
            product(
                kernel,
                depth,
                (m0, m),
                rhs,
                rhs_rs,
                n,
                dst,
                pixels,
                bias.is_some(),
            );
        }
    };
    if columns_outweigh || batch * tiles >= MIN_TILES_PER_THREAD * threads {
        (0..batch * tiles)
            .into_par_iter()
            .for_each_init(Vec::new, |col: &mut Vec<T>, piece| {
                let (b, rows) = (piece / tiles, tile_rows(piece % tiles));
                let rhs = right_hand_side(input, s, direct, b, 1, rows, col, false);
                write(b, rows, (0, s.c_out), rhs);
            });
        return;
    }
    let joint = if tiles == 1 { batch } else { 1 };
    let blocks = (BLOCKS_PER_THREAD * threads).min(s.c_out.div_ceil(MIN_BLOCK_ROWS));
    // Whole 16-row panels of the GEMM's micro-kernel.
    let block_rows = s.c_out.div_ceil(blocks.max(1)).next_multiple_of(16);
    let blocks: Vec<(usize, usize)> = (0..s.c_out)
        .step_by(block_rows)
        .map(|m0| (m0, block_rows.min(s.c_out - m0)))
        .collect();
    let mut col = Vec::new();
    // The joint product's result, `[c_out, joint·n]`, before it is spread over images.
    let mut staged = Vec::new();
    for first in (0..batch).step_by(joint) {
        for tile in 0..tiles {
            let (y0, y1) = tile_rows(tile);
            let n = (y1 - y0) * w_out;
            let ld = joint * n;
            if joint > 1 {
                staged.resize(s.c_out * ld, T::ZERO);
            }
            let stage = &SharedOut(staged.as_mut_ptr());
            let (rhs, rhs_rs) =
                right_hand_side(input, s, direct, first, joint, (y0, y1), &mut col, true);
            blocks.par_iter().for_each(|&(m0, m)| {
                if joint == 1 {
                    // Each block its own output channels.
                    write(first, (y0, y1), (m0, m), (rhs, rhs_rs));
                    return;
                }
                // SAFETY: the block writes rows m0 .. m0 + m of `staged`, then the same
                // output rows of each image: no other block's.
                unsafe {
                    product(
                        kernel,
                        depth,
                        (m0, m),
                        rhs,
                        rhs_rs,
                        ld,
                        stage.at(m0 * ld),
                        ld,
                        false,
                    );
                    for i in m0..m0 + m {
                        for j in 0..joint {
                            let from = std::slice::from_raw_parts(stage.at(i * ld + j * n), n);
                            let to = std::slice::from_raw_parts_mut(
                                shared.at(((first + j) * s.c_out + i) * pixels),
                                n,
                            );
                            if bias.is_some() {
                                to.iter_mut().zip(from).for_each(|(o, &v)| *o = *o + v);
                            } else {
                                to.copy_from_slice(from);
                            }
                        }
                    }
                }
            });
        }
    }
}

/// `kernel` `[c_out, c_in, k, k]` transposed to `[c_in·k·k, c_out]`, the layout
/// [`conv2d_input_grad_into`] takes. Made once per frozen kernel.
pub fn backward_kernel<T: Element>(kernel: &[T], s: &ConvShape) -> Vec<T> {
    let depth = s.c_in * s.k * s.k;
    assert_eq!(kernel.len(), s.c_out * depth, "kernel size");
    let mut out = vec![T::ZERO; kernel.len()];
    for (co, row) in kernel.chunks_exact(depth).enumerate() {
        for (tap, &v) in row.iter().enumerate() {
            out[tap * s.c_out + co] = v;
        }
    }
    out
}

/// `∂L/∂input` of [`conv2d_into`] for a batch, from `grad` `[batch, c_out, h_out, w_out]`
/// and [`backward_kernel`], written into `out` `[batch, c_in, h, w]` (overwritten).
///
/// Per tile of output rows, the transposed kernel times the gradient gives every tap's
/// share (`[c_in·k·k, pixels]`, the im2col block's adjoint), which is then added onto
/// the input pixels the taps read ("col2im"). The gradient needs no im2col of its own,
/// and a strided convolution costs what its forward does (convolving the zero-dilated
/// gradient with the flipped kernel would cost `stride²` times as much: 3× the time of
/// the encoder's downsamplers, measured).
pub fn conv2d_input_grad_into<T: Element>(
    grad: &[T],
    batch: usize,
    backward: &[T],
    s: &ConvShape,
    out: &mut [T],
) {
    let (h_out, w_out) = (s.out_h(), s.out_w());
    assert_eq!(
        s.dilation, 1,
        "the input gradient is for undilated kernels only"
    );
    assert_eq!(grad.len(), batch * s.c_out * h_out * w_out, "gradient size");
    assert_eq!(out.len(), batch * s.c_in * s.h * s.w, "input gradient size");
    assert_eq!(backward.len(), s.c_out * s.c_in * s.k * s.k, "kernel size");
    out.fill(T::ZERO);
    let pixels = h_out * w_out;
    let depth = s.c_in * s.k * s.k;
    let rows = rows_per_tile(batch, h_out, w_out);
    let tiles = h_out.div_ceil(rows);
    // A tile of `rows` output rows adds into `(rows − 1)·stride + k` input rows, and the
    // next tile starts `rows·stride` lower: tiles `waves` apart (the fewest with
    // `waves·rows·stride > (rows − 1)·stride + k − 1`) touch none in common, so each
    // wave's tiles run in parallel.
    let waves = ((rows - 1) * s.stride + s.k - 1) / (rows * s.stride) + 1;
    let shared = SharedOut(out.as_mut_ptr());
    let shared = &shared;
    for wave in 0..waves {
        let pieces: Vec<usize> = (0..batch * tiles)
            .filter(|p| (p % tiles) % waves == wave)
            .collect();
        pieces
            .into_par_iter()
            .for_each_init(Vec::new, |col: &mut Vec<T>, piece| {
                let (b, y0) = (piece / tiles, (piece % tiles) * rows);
                let y1 = (y0 + rows).min(h_out);
                let n = (y1 - y0) * w_out;
                col.resize(depth * n, T::ZERO);
                let g = &grad[b * s.c_out * pixels + y0 * w_out..];
                // SAFETY: `col` holds depth × n values and is this thread's own.
                unsafe {
                    product(
                        backward,
                        s.c_out,
                        (0, depth),
                        g,
                        pixels,
                        n,
                        col.as_mut_ptr(),
                        n,
                        false,
                    );
                }
                // The input rows this tile's taps read (none where it reads only the
                // padding after the end).
                let first = (y0 * s.stride).saturating_sub(s.padding).min(s.h);
                let last = ((y1 - 1) * s.stride + s.k)
                    .saturating_sub(s.padding)
                    .clamp(first, s.h);
                for (ci, taps) in col.chunks_exact(s.k * s.k * n).enumerate() {
                    let at = ((b * s.c_in + ci) * s.h + first) * s.w;
                    // SAFETY: the tiles of one wave add into disjoint input rows
                    // (above), and each image's rows are its own.
                    let rows = unsafe {
                        std::slice::from_raw_parts_mut(shared.at(at), (last - first) * s.w)
                    };
                    skelgs_core::simd!(scatter_channel(taps, s, (y0, y1), first, rows));
                }
            });
    }
}

/// Adds one input channel's `k²` rows of tap values (for output rows `y0..y1`) onto the
/// input pixels each tap read, `rows` holding the input rows from `first` on: the
/// adjoint of [`fill_channel`].
#[inline(always)]
fn scatter_channel<T: Element>(
    taps: &[T],
    s: &ConvShape,
    (y0, y1): (usize, usize),
    first: usize,
    rows: &mut [T],
) {
    let w_out = s.out_w();
    let n = (y1 - y0) * w_out;
    let p = s.padding as isize;
    for ky in 0..s.k {
        for kx in 0..s.k {
            let row = &taps[(ky * s.k + kx) * n..][..n];
            let shift = kx as isize - p;
            // Output x adds into input x·stride + shift, for x in lo..hi (inside).
            let lo = ((-shift).max(0) as usize).div_ceil(s.stride);
            let hi = ((s.w as isize - shift + s.stride as isize - 1) / s.stride as isize)
                .clamp(lo as isize, w_out as isize) as usize;
            for (j, y) in (y0..y1).enumerate() {
                let iy = (y * s.stride + ky) as isize - p;
                if iy < 0 || iy >= s.h as isize {
                    continue;
                }
                let iy = iy as usize - first;
                let dst = &mut rows[iy * s.w..(iy + 1) * s.w];
                let src = &row[j * w_out..(j + 1) * w_out];
                if s.stride == 1 {
                    let d =
                        &mut dst[(lo as isize + shift) as usize..(hi as isize + shift) as usize];
                    d.iter_mut()
                        .zip(&src[lo..hi])
                        .for_each(|(d, &v)| *d = *d + v);
                } else {
                    for (x, &v) in src.iter().enumerate().take(hi).skip(lo) {
                        let ix = (x as isize * s.stride as isize + shift) as usize;
                        dst[ix] = dst[ix] + v;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_values as values;

    /// The definition, summed directly.
    fn naive(input: &[f64], kernel: &[f64], bias: &[f64], s: &ConvShape) -> Vec<f64> {
        let (h_out, w_out) = (s.out_h(), s.out_w());
        let mut out = vec![0.0; s.c_out * h_out * w_out];
        for co in 0..s.c_out {
            for y in 0..h_out {
                for x in 0..w_out {
                    let mut acc = bias[co];
                    for ci in 0..s.c_in {
                        for ky in 0..s.k {
                            for kx in 0..s.k {
                                let iy =
                                    (y * s.stride + ky * s.dilation) as isize - s.padding as isize;
                                let ix =
                                    (x * s.stride + kx * s.dilation) as isize - s.padding as isize;
                                if iy >= 0 && ix >= 0 && (iy as usize) < s.h && (ix as usize) < s.w
                                {
                                    acc += kernel[((co * s.c_in + ci) * s.k + ky) * s.k + kx]
                                        * input[(ci * s.h + iy as usize) * s.w + ix as usize];
                                }
                            }
                        }
                    }
                    out[(co * h_out + y) * w_out + x] = acc;
                }
            }
        }
        out
    }

    /// The adjoint of [`naive`] (no bias), summed directly.
    fn naive_input_grad(grad: &[f64], kernel: &[f64], s: &ConvShape) -> Vec<f64> {
        let (h_out, w_out) = (s.out_h(), s.out_w());
        let mut gx = vec![0.0; s.c_in * s.h * s.w];
        for co in 0..s.c_out {
            for y in 0..h_out {
                for x in 0..w_out {
                    for ci in 0..s.c_in {
                        for ky in 0..s.k {
                            for kx in 0..s.k {
                                let iy = (y * s.stride + ky) as isize - s.padding as isize;
                                let ix = (x * s.stride + kx) as isize - s.padding as isize;
                                if iy >= 0 && ix >= 0 && (iy as usize) < s.h && (ix as usize) < s.w
                                {
                                    gx[(ci * s.h + iy as usize) * s.w + ix as usize] += kernel
                                        [((co * s.c_in + ci) * s.k + ky) * s.k + kx]
                                        * grad[(co * h_out + y) * w_out + x];
                                }
                            }
                        }
                    }
                }
            }
        }
        gx
    }

    fn shapes() -> Vec<ConvShape> {
        shapes_with(&[(3, 1, 1), (3, 0, 2), (1, 0, 1), (3, 1, 2), (1, 0, 2)], 1)
    }

    /// ISNet's dilated 3×3 convolutions ("same" padding = dilation), and one unpadded.
    fn dilated_shapes() -> Vec<ConvShape> {
        let mut v = shapes_with(&[(3, 2, 1), (3, 0, 1), (3, 2, 2)], 2);
        v.extend(shapes_with(&[(3, 4, 1)], 4));
        v
    }

    fn shapes_with(cases: &[(usize, usize, usize)], dilation: usize) -> Vec<ConvShape> {
        let mut v = Vec::new();
        // Padding after the end too: by two, a 1×1 kernel's last output rows read
        // nothing but padding.
        for (&(k, padding, stride), pad_end) in cases.iter().flat_map(|c| [(c, 0), (c, 1), (c, 2)])
        {
            // Sizes around the tile width, so some tiles are partial; odd and even sides.
            for (h, w) in [(7, 6), (6, 7), (40, 33), (3, 1100)] {
                v.push(ConvShape {
                    c_in: 3,
                    h,
                    w,
                    c_out: 5,
                    k,
                    padding,
                    pad_end,
                    stride,
                    dilation,
                });
            }
        }
        // Only shapes with at least one output pixel.
        v.retain(|s| {
            let pad = 2 * s.padding + s.pad_end;
            s.h + pad >= s.span() && s.w + pad >= s.span()
        });
        v
    }

    #[test]
    fn forward_matches_the_definition() {
        for s in shapes().into_iter().chain(dilated_shapes()) {
            let input = values(s.c_in * s.h * s.w, 1);
            let kernel = values(s.c_out * s.c_in * s.k * s.k, 2);
            let bias = values(s.c_out, 3);
            let got = conv2d(&input, &kernel, Some(&bias), &s);
            let want = naive(&input, &kernel, &bias, &s);
            for (a, b) in got.iter().zip(&want) {
                assert!((a - b).abs() < 1e-12, "{s:?}: {a} vs {b}");
            }
            let no_bias = conv2d(&input, &kernel, None, &s);
            let want = naive(&input, &kernel, &vec![0.0; s.c_out], &s);
            for (a, b) in no_bias.iter().zip(&want) {
                assert!((a - b).abs() < 1e-12, "{s:?} without bias: {a} vs {b}");
            }
        }
    }

    /// Batches of one and three images, on one thread and on three, with 70 output
    /// channels: images with more pixels than that are split into tiles (small ones
    /// where the threads need more pieces), smaller ones by output channels into blocks
    /// (a partial last block), three-image batches then as one product (a 1×1 kernel
    /// too). Every way gives the definition's values for every image.
    #[test]
    fn batches_split_by_tiles_or_by_channels_match_the_definition() {
        let cases = [
            (5, 6, 3, 1, 1),
            (40, 33, 3, 1, 1),
            (9, 8, 3, 0, 2),
            (6, 5, 1, 0, 1),
            (3, 4, 1, 0, 1),
            (4, 3, 3, 1, 1),
        ];
        for (threads, batch) in [(1, 1), (1, 3), (3, 1), (3, 3)] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            for (h, w, k, padding, stride) in cases {
                let s = ConvShape {
                    c_in: 4,
                    h,
                    w,
                    c_out: 70,
                    k,
                    padding,
                    pad_end: 0,
                    stride,
                    dilation: 1,
                };
                let image = s.c_in * h * w;
                let input = values(batch * image, 7);
                let kernel = values(s.c_out * s.c_in * k * k, 8);
                let bias = values(s.c_out, 9);
                let per_out = s.c_out * s.out_h() * s.out_w();
                for bias in [Some(&bias[..]), None] {
                    // Stale values in `out`: they must be overwritten.
                    let mut got = vec![7.0; batch * per_out];
                    pool.install(|| conv2d_into(&input, batch, &kernel, bias, &s, &mut got));
                    let zeros = vec![0.0; s.c_out];
                    for b in 0..batch {
                        let image = &input[b * image..(b + 1) * image];
                        let want = naive(image, &kernel, bias.unwrap_or(&zeros), &s);
                        for (a, w) in got[b * per_out..(b + 1) * per_out].iter().zip(&want) {
                            assert!(
                                (a - w).abs() < 1e-12,
                                "{threads} threads, {s:?}, image {b} of {batch}, bias {}: \
                                 {a} vs {w}",
                                bias.is_some()
                            );
                        }
                    }
                }
            }
        }
    }

    /// The input gradient is the adjoint of the (linear) forward: each tap's weight times
    /// the output's gradient, added onto the input pixel the tap read. With fewer and
    /// more output channels than input, for batches of one and two images, on one
    /// thread and on three (where tiles of one row need three waves to stay apart).
    #[test]
    fn the_input_gradient_is_the_adjoint() {
        for (threads, batch) in [(1, 1), (3, 2)] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            for base in shapes() {
                for (c_in, c_out) in [(3, 5), (5, 3)] {
                    let s = ConvShape {
                        c_in,
                        c_out,
                        ..base
                    };
                    let (image, per_out) = (c_in * s.h * s.w, c_out * s.out_h() * s.out_w());
                    let kernel = values(c_out * c_in * s.k * s.k, 5);
                    let grad = values(batch * per_out, 6);
                    // Stale values in `gx`: they must be overwritten.
                    let mut gx = vec![7.0; batch * image];
                    pool.install(|| {
                        conv2d_input_grad_into(
                            &grad,
                            batch,
                            &backward_kernel(&kernel, &s),
                            &s,
                            &mut gx,
                        )
                    });
                    for b in 0..batch {
                        let want = naive_input_grad(&grad[b * per_out..][..per_out], &kernel, &s);
                        for (a, w) in gx[b * image..][..image].iter().zip(&want) {
                            assert!(
                                (a - w).abs() < 1e-12,
                                "{threads} threads, {s:?}, image {b} of {batch}: {a} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
