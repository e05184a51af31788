//! Figures: the probe's heat map and learning curves (plotters), frame grids (PNG) and
//! evaluation GIFs.

use std::path::Path;
use std::sync::OnceLock;

use candle_core::{DType, Tensor};
use image::{imageops, Rgb, RgbImage};
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::error::{Error, Result};

/// The font plotters draws text with, read once from the system (fonts-dejavu-core).
const FONT_PATHS: &[&str] = &["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/TTF/DejaVuSans.ttf"];

fn ensure_font() -> Result<()> {
    static READY: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    READY
        .get_or_init(|| {
            let bytes = FONT_PATHS.iter().find_map(|p| std::fs::read(p).ok()).ok_or_else(|| {
                format!("no font for the plots: none of {FONT_PATHS:?} exists (apt-get install fonts-dejavu-core; scripts/setup.sh does)")
            })?;
            plotters::style::register_font("sans-serif", FontStyle::Normal, Box::leak(bytes.into_boxed_slice())).map_err(|_| "cannot read the DejaVu font".to_string())
        })
        .clone()
        .map_err(Error::Msg)
}

fn plot_error(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Msg(format!("{}: {e}", path.display()))
}

/// A heat map of `values[row][col]` in [0, 1] (clamped), each cell labelled with its value.
pub fn heatmap(path: &Path, title: &str, rows: &[String], cols: &[String], values: &[Vec<f64>]) -> Result<()> {
    ensure_font()?;
    let (cell_w, cell_h, left, top) = (110u32, 44u32, 70u32, 60u32);
    let width = (left + cell_w * cols.len() as u32 + 20).max(20 + 8 * title.len() as u32);
    let size = (width, top + cell_h * rows.len() as u32 + 20);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let font = ("sans-serif", 16).into_font();
    root.draw(&Text::new(title.to_string(), (10, 10), ("sans-serif", 20).into_font()))
        .map_err(|e| plot_error(path, e))?;
    for (j, c) in cols.iter().enumerate() {
        root.draw(&Text::new(c.clone(), ((left + cell_w * j as u32 + 8) as i32, (top - 22) as i32), font.clone()))
            .map_err(|e| plot_error(path, e))?;
    }
    for (i, r) in rows.iter().enumerate() {
        let y = (top + cell_h * i as u32) as i32;
        root.draw(&Text::new(r.clone(), (10, y + 12), font.clone())).map_err(|e| plot_error(path, e))?;
        for (j, v) in values[i].iter().enumerate() {
            let x = (left + cell_w * j as u32) as i32;
            let shade = v.clamp(0.0, 1.0);
            let colour = ViridisRGB::get_color(shade);
            root.draw(&Rectangle::new([(x, y), (x + cell_w as i32 - 2, y + cell_h as i32 - 2)], colour.filled()))
                .map_err(|e| plot_error(path, e))?;
            let ink = if shade > 0.6 { BLACK } else { WHITE };
            root.draw(&Text::new(format!("{v:.2}"), (x + 30, y + 12), font.clone().color(&ink)))
                .map_err(|e| plot_error(path, e))?;
        }
    }
    root.present().map_err(|e| plot_error(path, e))
}

/// One heat map of [`heat_over_steps`]: `values[row][col]`, a row per labelled dimension and
/// a column per step, shaded from 0 to the panel's largest value.
pub struct HeatPanel {
    pub title: String,
    pub rows: Vec<String>,
    pub steps: Vec<u64>,
    pub values: Vec<Vec<f64>>,
}

/// Heat maps stacked top to bottom (viridis; NaN cells grey), with row labels, the step of
/// every few columns and each panel's colour range in its title.
pub fn heat_over_steps(path: &Path, panels: &[HeatPanel]) -> Result<()> {
    ensure_font()?;
    let (cell_w, cell_h, left, head) = (18i32, 16i32, 150i32, 44i32);
    let cols = panels.iter().map(|p| p.steps.len()).max().unwrap_or(0).max(1) as i32;
    let height: i32 = panels.iter().map(|p| head + cell_h * p.rows.len() as i32 + 24).sum();
    let title = panels.iter().map(|p| 8 * (p.title.len() as i32 + 16)).max().unwrap_or(0);
    let width = (left + cell_w * cols + 20).max(title);
    let root = BitMapBackend::new(path, (width as u32, (height + 10) as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let (font, small) = (("sans-serif", 13).into_font(), ("sans-serif", 11).into_font());
    let mut top = 10;
    for p in panels {
        let max = p.values.iter().flatten().copied().filter(|v| v.is_finite()).fold(0f64, f64::max);
        let title = format!("{} (0 to {max:.3})", p.title);
        root.draw(&Text::new(title, (10, top), ("sans-serif", 16).into_font())).map_err(|e| plot_error(path, e))?;
        let y0 = top + head;
        let every = (p.steps.len() / 8).max(1);
        for (j, step) in p.steps.iter().enumerate().filter(|(j, _)| j % every == 0) {
            let x = left + cell_w * j as i32;
            let label =
                if step % 1000 == 0 { format!("{}k", step / 1000) } else { format!("{:.1}k", *step as f64 / 1e3) };
            root.draw(&Text::new(label, (x, y0 - 16), small.clone())).map_err(|e| plot_error(path, e))?;
        }
        for (i, (name, row)) in p.rows.iter().zip(&p.values).enumerate() {
            let y = y0 + cell_h * i as i32;
            root.draw(&Text::new(name.clone(), (10, y + 1), font.clone())).map_err(|e| plot_error(path, e))?;
            for (j, v) in row.iter().enumerate() {
                let x = left + cell_w * j as i32;
                let colour = match v.is_finite() {
                    true => ViridisRGB::get_color(if max > 0.0 { v / max } else { 0.0 }),
                    false => RGBColor(200, 200, 200),
                };
                root.draw(&Rectangle::new([(x, y), (x + cell_w - 1, y + cell_h - 1)], colour.filled()))
                    .map_err(|e| plot_error(path, e))?;
            }
        }
        top = y0 + cell_h * p.rows.len() as i32 + 24;
    }
    root.present().map_err(|e| plot_error(path, e))
}

/// A grid of RGB frames (rows of equal-size images), scaled 2x, with a small gap.
pub fn frame_grid(path: &Path, rows: &[Vec<RgbImage>], labels: &Labels) -> Result<()> {
    grid(rows, labels)?.save(path).map_err(|e| plot_error(path, e))
}

/// What a frame grid's rows and columns show, written at the left of each row and above
/// each column (either may be empty).
pub struct Labels {
    pub rows: Vec<String>,
    pub cols: Vec<String>,
}

/// Rows of equal-size frames as one image, each frame scaled 2x, with a 2-pixel gap, and the
/// labels in a margin.
pub fn grid(rows: &[Vec<RgbImage>], labels: &Labels) -> Result<RgbImage> {
    ensure_font()?;
    let (w, h) = rows
        .first()
        .and_then(|r| r.first())
        .map(|i| i.dimensions())
        .ok_or_else(|| Error::Msg("frame_grid: no frames".into()))?;
    let (tw, th, gap) = (w * 2, h * 2, 2);
    let left = labels.rows.iter().map(|l| 7 * l.len() as u32 + 10).max().unwrap_or(0);
    let top = if labels.cols.is_empty() { 0 } else { 18 };
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0) as u32;
    let size = (left + (tw + gap) * cols - gap, top + (th + gap) * rows.len() as u32 - gap);
    let mut grid = RgbImage::from_pixel(size.0, size.1, Rgb([255, 255, 255]));
    for (i, row) in rows.iter().enumerate() {
        for (j, img) in row.iter().enumerate() {
            let big = imageops::resize(img, tw, th, imageops::FilterType::Nearest);
            let at = (left + j as u32 * (tw + gap), top + i as u32 * (th + gap));
            imageops::replace(&mut grid, &big, at.0 as i64, at.1 as i64);
        }
    }
    let rows_at = labels.rows.iter().enumerate().map(|(i, l)| (l, 4, top + i as u32 * (th + gap) + th / 2 - 6));
    let cols_at = labels.cols.iter().enumerate().map(|(j, l)| (l, left + j as u32 * (tw + gap) + 2, 2));
    let placed: Vec<(&String, u32, u32)> = rows_at.chain(cols_at).collect();
    {
        let area = BitMapBackend::with_buffer(grid.as_mut(), size).into_drawing_area();
        let font = ("sans-serif", 13).into_font();
        for (label, x, y) in placed {
            let text = Text::new(label.clone(), (x as i32, y as i32), font.clone());
            area.draw(&text).map_err(|e| Error::Msg(format!("frame grid: {e}")))?;
        }
        area.present().map_err(|e| Error::Msg(format!("frame grid: {e}")))?;
    }
    Ok(grid)
}

/// An animated GIF of `frames`, `delay_ms` each, looping.
pub fn gif(path: &Path, frames: &[RgbImage], delay_ms: u32) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, DynamicImage, Frame};
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    enc.set_repeat(Repeat::Infinite).map_err(|e| plot_error(path, e))?;
    let delay = Delay::from_numer_denom_ms(delay_ms, 1);
    enc.encode_frames(
        frames.iter().map(|f| Frame::from_parts(DynamicImage::ImageRgb8(f.clone()).into_rgba8(), 0, 0, delay)),
    )
    .map_err(|e| plot_error(path, e))
}

/// A named series of (x, y) points.
pub type Series = (String, Vec<(f64, f64)>);

/// A run's learning curves: the evaluation return on top, then the other series under
/// headings. [`curve_page`] draws it.
pub struct CurvePage {
    /// The evaluation return's mean and mean ± std at each evaluation.
    pub eval: Vec<BandPoint>,
    /// The training episodes' mean return between rows.
    pub train: Vec<(f64, f64)>,
    /// The random policy's mean return, drawn dashed across the chart.
    pub random: Option<f64>,
    /// The evaluation success rate, where the task reports one.
    pub success: Vec<(f64, f64)>,
    /// (heading, panels), one small chart per series.
    pub groups: Vec<(String, Vec<Series>)>,
}

const PANEL: (u32, u32) = (320, 210);
const COLUMNS: usize = 4;
const HEADLINE: u32 = 380;
const HEADING: u32 = 30;

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// The range of `values` with a margin, a flat one widened so that it shows.
fn padded(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (lo, hi) = values.filter(|v| v.is_finite()).fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    let pad = if hi > lo { (hi - lo) * 0.05 } else { (lo.abs() * 0.1).max(1.0) };
    (lo - pad)..(hi + pad)
}

/// The page of [`CurvePage`]: the return chart (with the success rate beside it where
/// there is one), then each group's heading over its panels, four to a row.
pub fn curve_page(path: &Path, x_label: &str, page: &CurvePage) -> Result<()> {
    ensure_font()?;
    let width = PANEL.0 * COLUMNS as u32;
    let rows = |panels: &[Series]| panels.len().div_ceil(COLUMNS) as u32;
    let height = HEADLINE + page.groups.iter().map(|(_, p)| HEADING + PANEL.1 * rows(p)).sum::<u32>();
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let (top, mut rest) = root.split_vertically(HEADLINE);
    if page.success.len() > 1 {
        let (left, right) = top.split_horizontally(width * 2 / 3);
        returns(&left, path, x_label, page)?;
        panel(&right, path, x_label, &("eval_success".to_string(), page.success.clone()))?;
    } else {
        returns(&top, path, x_label, page)?;
    }
    for (heading, panels) in &page.groups {
        let (head, below) = rest.split_vertically(HEADING);
        head.draw(&Text::new(heading.clone(), (10, 6), ("sans-serif", 20).into_font()))
            .map_err(|e| plot_error(path, e))?;
        let (grid, after) = below.split_vertically(PANEL.1 * rows(panels));
        let cells = grid.split_evenly((rows(panels) as usize, COLUMNS));
        for (area, series) in cells.iter().zip(panels) {
            panel(area, path, x_label, series)?;
        }
        rest = after;
    }
    root.present().map_err(|e| plot_error(path, e))
}

/// The return chart: the evaluation mean over its ± std band, the training episodes'
/// return, and the random policy's as a dashed line.
fn returns(area: &Area, path: &Path, x_label: &str, page: &CurvePage) -> Result<()> {
    let eval: Vec<BandPoint> =
        page.eval.iter().copied().filter(|p| [p.x, p.mean, p.low, p.high].iter().all(|v| v.is_finite())).collect();
    let train: Vec<(f64, f64)> = page.train.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
    let xs = eval.iter().map(|p| p.x).chain(train.iter().map(|p| p.0));
    let (x0, x1) = xs.fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(x), b.max(x)));
    if x0 > x1 {
        return Ok(());
    }
    let ys = eval.iter().flat_map(|p| [p.low, p.high]).chain(train.iter().map(|p| p.1)).chain(page.random);
    let mut chart = ChartBuilder::on(area)
        .caption("return", ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1.max(x0 + 1.0), padded(ys))
        .map_err(|e| plot_error(path, e))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .light_line_style(WHITE)
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    let band: Vec<(f64, f64)> =
        eval.iter().map(|p| (p.x, p.high)).chain(eval.iter().rev().map(|p| (p.x, p.low))).collect();
    chart.draw_series([Polygon::new(band, BLUE.mix(0.15).filled())]).map_err(|e| plot_error(path, e))?;
    let legend =
        |color: RGBColor| move |(x, y): (i32, i32)| PathElement::new([(x, y), (x + 18, y)], color.stroke_width(2));
    chart
        .draw_series(LineSeries::new(eval.iter().map(|p| (p.x, p.mean)), BLUE.stroke_width(2)).point_size(3))
        .map_err(|e| plot_error(path, e))?
        .label("evaluation (mean ± std)")
        .legend(legend(BLUE));
    if !train.is_empty() {
        let grey = RGBColor(150, 150, 150);
        chart
            .draw_series(LineSeries::new(train, grey.stroke_width(1)))
            .map_err(|e| plot_error(path, e))?
            .label("training episodes")
            .legend(legend(grey));
    }
    if let Some(r) = page.random {
        chart
            .draw_series(DashedLineSeries::new([(x0, r), (x1.max(x0 + 1.0), r)], 8, 6, RED.stroke_width(2)))
            .map_err(|e| plot_error(path, e))?
            .label("random policy")
            .legend(legend(RED));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(|e| plot_error(path, e))
}

/// One small line chart of a series.
fn panel(area: &Area, path: &Path, x_label: &str, (name, points): &Series) -> Result<()> {
    let finite: Vec<(f64, f64)> = points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
    let Some((x0, x1)) = finite.iter().map(|p| (p.0, p.0)).reduce(|(a, b), (x, _)| (a.min(x), b.max(x))) else {
        return Ok(());
    };
    let mut chart = ChartBuilder::on(area)
        .caption(name.as_str(), ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(28)
        .y_label_area_size(52)
        .build_cartesian_2d(x0..x1.max(x0 + 1.0), padded(finite.iter().map(|p| p.1)))
        .map_err(|e| plot_error(path, e))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .x_labels(4)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .light_line_style(WHITE)
        .y_labels(5)
        .label_style(("sans-serif", 11))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    chart.draw_series(LineSeries::new(finite, &BLUE)).map_err(|e| plot_error(path, e))?;
    Ok(())
}

/// One point of a curve with its interval.
#[derive(Debug, Clone, Copy)]
pub struct BandPoint {
    pub x: f64,
    pub mean: f64,
    pub low: f64,
    pub high: f64,
}

/// Series drawn on one chart, each as its mean line over a shaded band: `series` holds
/// (name, points); `axes` the x and y labels.
pub fn bands(path: &Path, title: &str, axes: [&str; 2], series: &[(String, Vec<BandPoint>)]) -> Result<()> {
    ensure_font()?;
    let finite = |p: &BandPoint| [p.x, p.mean, p.low, p.high].iter().all(|v| v.is_finite());
    let points = || series.iter().flat_map(|(_, p)| p.iter()).filter(|p| finite(p));
    if points().next().is_none() {
        return Ok(());
    }
    let (x0, x1) = points().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.x), b.max(p.x)));
    let root = BitMapBackend::new(path, (720, 440)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1.max(x0 + 1.0), padded(points().flat_map(|p| [p.low, p.high])))
        .map_err(|e| plot_error(path, e))?;
    chart
        .configure_mesh()
        .x_desc(axes[0])
        .y_desc(axes[1])
        .x_label_formatter(&|x| format!("{x:.0}"))
        .light_line_style(WHITE)
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    for (i, (name, p)) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let kept: Vec<BandPoint> = p.iter().copied().filter(finite).collect();
        let outline: Vec<(f64, f64)> =
            kept.iter().map(|p| (p.x, p.high)).chain(kept.iter().rev().map(|p| (p.x, p.low))).collect();
        chart.draw_series([Polygon::new(outline, color.mix(0.2).filled())]).map_err(|e| plot_error(path, e))?;
        chart
            .draw_series(LineSeries::new(kept.iter().map(|p| (p.x, p.mean)), color.stroke_width(2)))
            .map_err(|e| plot_error(path, e))?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    root.present().map_err(|e| plot_error(path, e))
}

/// Network frames (N, 3, H, W) in [-0.5, 0.5] as RGB images.
pub fn to_images(x: &Tensor) -> Result<Vec<RgbImage>> {
    let u8s =
        ((x.clamp(-0.5, 0.5)? + 0.5)? * 255.0)?.round()?.to_dtype(DType::U8)?.permute((0, 2, 3, 1))?.contiguous()?;
    let (n, h, w, _) = u8s.dims4()?;
    (0..n)
        .map(|i| {
            RgbImage::from_raw(w as u32, h as u32, u8s.get(i)?.flatten_all()?.to_vec1::<u8>()?)
                .ok_or_else(|| Error::Msg("bad frame".into()))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_opens_with_the_return_band_and_the_random_line() {
        let path = std::env::temp_dir().join(format!("cip-curves-{}.png", std::process::id()));
        let eval = (0..5)
            .map(|i| {
                let x = 1000.0 * i as f64;
                BandPoint { x, mean: 10.0 * i as f64, low: 10.0 * i as f64 - 4.0, high: 10.0 * i as f64 + 4.0 }
            })
            .collect();
        let loss: Series = ("loss".into(), vec![(0.0, 3.0), (10.0, 1.0)]);
        let page = CurvePage {
            eval,
            train: vec![(500.0, 2.0), (2500.0, 15.0)],
            random: Some(5.0),
            success: Vec::new(),
            groups: vec![("world model".into(), vec![loss.clone(); 5])],
        };
        curve_page(&path, "env steps", &page).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        std::fs::remove_file(&path).ok();
        // The headline, then one heading over two rows of panels (five panels, four a row).
        assert_eq!(img.dimensions(), (4 * PANEL.0, HEADLINE + HEADING + 2 * PANEL.1));
        // Lines are anti-aliased: count the pixels near each pure colour.
        let count = |rgb: [i32; 3], ys: std::ops::Range<u32>| {
            let near = |p: [u8; 3]| p.iter().zip(rgb).all(|(&c, want)| (c as i32 - want).abs() < 110);
            ys.flat_map(|y| (0..img.width()).map(move |x| (x, y))).filter(|&(x, y)| near(img.get_pixel(x, y).0)).count()
        };
        assert!(count([255, 0, 0], 0..HEADLINE) > 50, "the dashed random line is in the headline");
        assert!(count([0, 0, 255], 0..HEADLINE) > 50, "and the evaluation mean");
        let below = count([0, 0, 255], HEADLINE..img.height());
        assert!(below > 50, "the panels below are drawn: {below}");
    }
}
