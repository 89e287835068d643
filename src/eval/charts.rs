//! The evaluation's figures as SVG: per-class accuracy (the paper's Fig. 4), confusion matrices,
//! training curves and the 2-D feature embedding (Fig. 5). SVG keeps the build free of font
//! rasterisers and bitmap encoders, and any browser or document tool shows it.

use std::path::Path;

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::atomic;
use crate::runs::EpochMetrics;

/// One colour per series (RGB, Depth, RGB-D and the curves' stages).
const SERIES: [RGBColor; 3] = [
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
];

const FONT: &str = "sans-serif";

/// Draws into an SVG of `size` pixels and writes it to `path` atomically.
fn write_svg(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<SVGBackend, Shift>) -> Result<()>,
) -> Result<()> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        draw(&root)?;
        root.present().map_err(plot_error)?;
    }
    atomic::write(path, svg.as_bytes())
}

fn plot_error<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> anyhow::Error {
    anyhow!("cannot draw the figure: {e}")
}

fn label_style(size: u32, pos: Pos) -> TextStyle<'static> {
    TextStyle::from((FONT, size).into_font()).pos(pos)
}

/// Space a legend of these names takes on the right.
fn legend_width(names: &[&str]) -> u32 {
    names.iter().map(|n| n.len()).max().unwrap_or(0) as u32 * 7 + 40
}

/// A legend of coloured squares and names, drawn from `(x, y)` down, outside the plot.
fn legend(
    root: &DrawingArea<SVGBackend, Shift>,
    (x, y): (i32, i32),
    entries: &[(&str, RGBAColor)],
) -> Result<()> {
    let style = label_style(12, Pos::new(HPos::Left, VPos::Center));
    for (i, (name, color)) in entries.iter().enumerate() {
        let row = y + 18 * i as i32;
        root.draw(&Rectangle::new(
            [(x, row - 5), (x + 10, row + 5)],
            color.filled(),
        ))
        .map_err(plot_error)?;
        root.draw(&Text::new(*name, (x + 16, row), &style))
            .map_err(plot_error)?;
    }
    Ok(())
}

/// Horizontal grouped bars: for each class (one row), one bar per series, accuracy in percent.
/// A class without test samples in a series gets no bar.
pub fn per_class_accuracy(
    path: &Path,
    title: &str,
    classes: &[String],
    series: &[(&str, Vec<Option<f64>>)],
) -> Result<()> {
    let rows = classes.len();
    let name_width = classes.iter().map(|c| c.len()).max().unwrap_or(4) as u32 * 7 + 16;
    let height = 110 + 10 * (series.len().max(1) as u32 + 1) * rows as u32;
    let names: Vec<&str> = series.iter().map(|(n, _)| *n).collect();
    let key = legend_width(&names);
    write_svg(path, (name_width + 620 + key, height), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 18))
            .margin(12)
            .margin_left(name_width)
            .margin_right(12 + key)
            .x_label_area_size(36)
            .build_cartesian_2d(0.0..100.0, 0.0..rows as f64)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .y_labels(0)
            .x_desc("accuracy (%)")
            .draw()
            .map_err(plot_error)?;
        let bar = 0.8 / series.len().max(1) as f64;
        for (s, (_, values)) in series.iter().enumerate() {
            let color = SERIES[s % SERIES.len()];
            chart
                .draw_series(values.iter().enumerate().filter_map(|(row, v)| {
                    // Row 0 at the top, as in a table.
                    let top = rows as f64 - row as f64 - 0.1 - s as f64 * bar;
                    v.map(|v| Rectangle::new([(0.0, top - bar), (100.0 * v, top)], color.filled()))
                }))
                .map_err(plot_error)?;
        }
        let entries: Vec<(&str, RGBAColor)> = names
            .iter()
            .enumerate()
            .map(|(s, n)| (*n, SERIES[s % SERIES.len()].to_rgba()))
            .collect();
        let (right, top) = chart.backend_coord(&(100.0, rows as f64));
        legend(root, (right + 16, top + 8), &entries)?;
        let style = label_style(12, Pos::new(HPos::Right, VPos::Center));
        for (row, class) in classes.iter().enumerate() {
            let (x, y) = chart.backend_coord(&(0.0, rows as f64 - row as f64 - 0.5));
            root.draw(&Text::new(class.as_str(), (x - 6, y), &style))
                .map_err(plot_error)?;
        }
        Ok(())
    })
}

/// A confusion matrix (rows: true class, columns: predicted), shaded by each row's fractions.
pub fn confusion_matrix(
    path: &Path,
    title: &str,
    classes: &[String],
    matrix: &[Vec<usize>],
) -> Result<()> {
    let shade: Vec<Vec<f64>> = matrix
        .iter()
        .map(|row| {
            let total = row.iter().sum::<usize>().max(1) as f64;
            row.iter().map(|&count| count as f64 / total).collect()
        })
        .collect();
    let text: Vec<Vec<String>> = matrix
        .iter()
        .map(|row| {
            row.iter()
                .map(|&c| if c > 0 { c.to_string() } else { String::new() })
                .collect()
        })
        .collect();
    heat_map(
        path,
        title,
        classes,
        classes,
        &shade,
        &text,
        "rows: true class, columns: predicted",
    )
}

/// A grid of cells shaded by `shade` (0 white … 1 dark blue), each with its `text` where
/// there is room, row labels on the left, column labels below, `caption` under it all.
pub fn heat_map(
    path: &Path,
    title: &str,
    rows: &[String],
    columns: &[String],
    shade: &[Vec<f64>],
    text: &[Vec<String>],
    caption: &str,
) -> Result<()> {
    let k = rows.len().max(columns.len());
    let cell = (480 / k.max(1)).clamp(14, 60);
    let width =
        |labels: &[String]| labels.iter().map(|c| c.len()).max().unwrap_or(4) as i32 * 7 + 16;
    let (row_width, column_height) = (width(rows), width(columns));
    let (grid_w, grid_h) = ((cell * columns.len()) as i32, (cell * rows.len()) as i32);
    let size = (
        (row_width + grid_w + 40)
            .max(title.len() as i32 * 10 + 20)
            .max(caption.len() as i32 * 7 + 20) as u32,
        (column_height + grid_h + 70) as u32,
    );
    write_svg(path, size, |root| {
        let (left, top) = (row_width, 40);
        root.draw(&Text::new(
            title,
            (size.0 as i32 / 2, 20),
            label_style(18, Pos::new(HPos::Center, VPos::Center)),
        ))
        .map_err(plot_error)?;
        for (i, (row, words)) in shade.iter().zip(text).enumerate() {
            for (j, (&f, word)) in row.iter().zip(words).enumerate() {
                let f = f.clamp(0.0, 1.0);
                let tone = |full: f64, dark: f64| (full - (full - dark) * f).round() as u8;
                let color = RGBColor(tone(255.0, 8.0), tone(255.0, 48.0), tone(255.0, 107.0));
                let x = left + (j * cell) as i32;
                let y = top + (i * cell) as i32;
                root.draw(&Rectangle::new(
                    [(x, y), (x + cell as i32, y + cell as i32)],
                    color.filled(),
                ))
                .map_err(plot_error)?;
                if cell >= 28 && !word.is_empty() {
                    let ink = if f > 0.5 { WHITE } else { BLACK };
                    let centre = (x + cell as i32 / 2, y + cell as i32 / 2);
                    root.draw(&Text::new(
                        word.as_str(),
                        centre,
                        label_style(12, Pos::new(HPos::Center, VPos::Center)).color(&ink),
                    ))
                    .map_err(plot_error)?;
                }
            }
        }
        root.draw(&Rectangle::new(
            [(left, top), (left + grid_w, top + grid_h)],
            BLACK.stroke_width(1),
        ))
        .map_err(plot_error)?;
        let row_style = label_style(11, Pos::new(HPos::Right, VPos::Center));
        let column_style = label_style(11, Pos::new(HPos::Right, VPos::Center))
            .transform(FontTransform::Rotate270);
        for (i, label) in rows.iter().enumerate() {
            let middle = (i * cell + cell / 2) as i32;
            root.draw(&Text::new(
                label.as_str(),
                (left - 4, top + middle),
                &row_style,
            ))
            .map_err(plot_error)?;
        }
        for (j, label) in columns.iter().enumerate() {
            let middle = (j * cell + cell / 2) as i32;
            root.draw(&Text::new(
                label.as_str(),
                (left + middle, top + grid_h + 4),
                &column_style,
            ))
            .map_err(plot_error)?;
        }
        let axes = label_style(12, Pos::new(HPos::Left, VPos::Center));
        root.draw(&Text::new(caption, (4, size.1 as i32 - 12), &axes))
            .map_err(plot_error)?;
        Ok(())
    })
}

/// Training loss (left) and training / validation accuracy (right) per epoch, one colour per
/// stage; validation solid, training faint.
pub fn training_curves(
    path: &Path,
    title: &str,
    stages: &[(&str, Vec<EpochMetrics>)],
) -> Result<()> {
    let epochs = stages
        .iter()
        .flat_map(|(_, h)| h.iter().map(|m| m.epoch))
        .max()
        .unwrap_or(1)
        .max(2) as f64;
    let max_loss = stages
        .iter()
        .flat_map(|(_, h)| h.iter().map(|m| m.train_loss))
        .filter(|l| l.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-3)
        * 1.05;
    write_svg(path, (1000, 420), |root| {
        let titled = root.titled(title, (FONT, 18)).map_err(plot_error)?;
        let (left, right) = titled.split_horizontally(500);
        let mut loss = ChartBuilder::on(&left)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(50)
            .build_cartesian_2d(1.0..epochs, 0.0..max_loss)
            .map_err(plot_error)?;
        loss.configure_mesh()
            .x_desc("epoch")
            .y_desc("training loss")
            .draw()
            .map_err(plot_error)?;
        let mut acc = ChartBuilder::on(&right)
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(50)
            .build_cartesian_2d(1.0..epochs, 0.0..100.0)
            .map_err(plot_error)?;
        acc.configure_mesh()
            .x_desc("epoch")
            .y_desc("accuracy (%)")
            .draw()
            .map_err(plot_error)?;
        for (s, (name, history)) in stages.iter().enumerate() {
            let color = SERIES[s % SERIES.len()];
            // Epochs without the value (no validation) are left out.
            let points = |f: fn(&EpochMetrics) -> Option<f64>| {
                history
                    .iter()
                    .filter_map(move |m| Some((m.epoch as f64, f(m)?)))
                    .collect::<Vec<_>>()
            };
            loss.draw_series(LineSeries::new(
                points(|m| Some(m.train_loss)),
                color.stroke_width(2),
            ))
            .map_err(plot_error)?
            .label(*name)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color.stroke_width(2)));
            acc.draw_series(LineSeries::new(
                points(|m| m.validation_accuracy.map(|v| 100.0 * v)),
                color.stroke_width(2),
            ))
            .map_err(plot_error)?
            .label(format!("{name} validation"))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color.stroke_width(2)));
            acc.draw_series(LineSeries::new(
                points(|m| Some(100.0 * m.train_accuracy)),
                color.mix(0.35).stroke_width(1),
            ))
            .map_err(plot_error)?
            .label(format!("{name} training"))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color.mix(0.35)));
        }
        loss.configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(plot_error)?;
        acc.configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(plot_error)?;
        Ok(())
    })
}

/// A 2-D embedding of the test features, one colour per class (a legend when there are few).
pub fn embedding(
    path: &Path,
    title: &str,
    classes: &[String],
    points: &[[f64; 2]],
    labels: &[usize],
) -> Result<()> {
    let bounds = |axis: usize| {
        let (lo, hi) = points.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| {
            (lo.min(p[axis]), hi.max(p[axis]))
        });
        let pad = ((hi - lo) * 0.05).max(1e-6);
        (lo - pad)..(hi + pad)
    };
    let with_legend = classes.len() <= 30;
    let names: Vec<&str> = classes.iter().map(String::as_str).collect();
    let key = if with_legend { legend_width(&names) } else { 0 };
    write_svg(path, (700 + key, 700), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 18))
            .margin(12)
            .margin_right(12 + key)
            .build_cartesian_2d(bounds(0), bounds(1))
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(0)
            .y_labels(0)
            .draw()
            .map_err(plot_error)?;
        let color = |class: usize| Palette99::pick(class).to_rgba();
        chart
            .draw_series(
                points
                    .iter()
                    .zip(labels)
                    .map(|(p, &l)| Circle::new((p[0], p[1]), 3, color(l).filled())),
            )
            .map_err(plot_error)?;
        if with_legend {
            let entries: Vec<(&str, RGBAColor)> = names
                .iter()
                .enumerate()
                .map(|(c, n)| (*n, color(c)))
                .collect();
            legend(root, (700, 50), &entries)?;
        }
        Ok(())
    })
}
