//! The figures of a run and of a sweep, as PNG: presence against scan (the paper's Fig. 5),
//! AUV and target trajectories (Fig. 6), posterior particle snapshots (Fig. 4), and the
//! fraction of runs declared against scan. Figures over the area shade the water too shallow
//! for the AUVs (land, from the scenario's bathymetry). Text uses an embedded font so that a figure does
//! not depend on the fonts of the machine that draws it.

use std::path::Path;
use std::sync::OnceLock;

use crate::{ReportError, Result};
use auvnet_science::engine::{AuvScanRecord, ScanRecord, Snapshot};
use auvnet_science::terrain::Terrain;
use auvnet_science::Vec2;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

/// Registers the embedded DejaVu Sans as plotters' "sans-serif".
pub fn register_font() -> Result<()> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .map_err(|_| "the embedded DejaVu Sans font did not load".to_string())
    })
    .clone()
    .map_err(ReportError::Font)
}

/// Turns a plotters drawing error into an error naming the figure.
pub fn drawing_error<E: std::error::Error + Send + Sync>(
    figure: &str,
) -> impl Fn(DrawingAreaErrorKind<E>) -> ReportError + '_ {
    move |error| ReportError::Drawing {
        figure: figure.to_owned(),
        message: error.to_string(),
    }
}

/// Colours for the AUVs, strategies and other series, in order.
pub fn series_colour(i: usize) -> RGBColor {
    const COLOURS: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
        RGBColor(23, 190, 207),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
    ];
    COLOURS[i % COLOURS.len()]
}

/// Every AUV id in the records, in order: an AUV that died mid-run is missing from the
/// later records, so the first record does not tell them all.
fn auv_ids(records: &[ScanRecord]) -> Vec<u32> {
    let ids: std::collections::BTreeSet<u32> = records
        .iter()
        .flat_map(|r| r.auvs.iter().map(|a| a.auv))
        .collect();
    ids.into_iter().collect()
}

/// AUV `id`'s rows, with their scans, where it has one.
fn rows(records: &[ScanRecord], id: u32) -> impl Iterator<Item = (u64, &AuvScanRecord)> {
    records
        .iter()
        .filter_map(move |r| r.auvs.iter().find(|a| a.auv == id).map(|a| (r.scan, a)))
}

fn km(m: f64) -> f64 {
    m / 1000.0
}

/// Presence of every replica against scan, with the declaration threshold and the scans
/// where the target is present shaded.
pub fn presence(records: &[ScanRecord], threshold: f64, title: &str, path: &Path) -> Result<()> {
    register_font()?;
    let err = drawing_error("the presence figure");
    let root = BitMapBackend::new(path, (900, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(&err)?;
    let last = records.last().map_or(1, |r| r.scan) as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..last, 0.0..1.0)
        .map_err(&err)?;
    chart
        .configure_mesh()
        .x_desc("scan k")
        .y_desc("presence probability q_k")
        .axis_desc_style(("sans-serif", 17))
        .label_style(("sans-serif", 14))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(&err)?;
    chart
        .draw_series(records.iter().filter(|r| r.truth.is_some()).map(|r| {
            let k = r.scan as f64;
            Rectangle::new(
                [(k - 0.5, 0.0), (k + 0.5, 1.0)],
                RGBColor(230, 230, 230).filled(),
            )
        }))
        .map_err(&err)?
        .label("target present")
        .legend(|(x, y)| {
            Rectangle::new(
                [(x, y - 5), (x + 16, y + 5)],
                RGBColor(220, 220, 220).filled(),
            )
        });
    chart
        .draw_series(DashedLineSeries::new(
            [(0.0, threshold), (last, threshold)],
            6,
            4,
            BLACK.stroke_width(1),
        ))
        .map_err(&err)?
        .label(format!("declaration threshold {threshold}"))
        .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], BLACK));
    let ids = auv_ids(records);
    let auvs = ids.len();
    for (i, &id) in ids.iter().enumerate() {
        let colour = series_colour(i);
        // Replicas that agree draw on top of each other: earlier ones wider, so all show.
        let width = 2 + 2 * (auvs - 1 - i) as u32;
        chart
            .draw_series(LineSeries::new(
                rows(records, id).map(|(scan, a)| (scan as f64, a.estimate.presence)),
                colour.stroke_width(width),
            ))
            .map_err(&err)?
            .label(format!("AUV {id} replica"))
            .legend(move |(x, y)| {
                PathElement::new([(x, y), (x + 16, y)], colour.stroke_width(width))
            });
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight).map_err(&err)?;
    root.present().map_err(&err)?;
    Ok(())
}

/// A chart of the sweep figures' style over `ranges`, with its mesh and axis labels
/// drawn; `y_label_area` is the room the y tick labels need.
fn line_chart<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, Shift>,
    figure: &str,
    title: &str,
    ranges: (std::ops::Range<f64>, std::ops::Range<f64>),
    (x_desc, y_desc): (&str, &str),
    y_label_area: u32,
) -> Result<AreaChart<'a, 'b>> {
    let err = drawing_error(figure);
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(45)
        .y_label_area_size(y_label_area)
        .build_cartesian_2d(ranges.0, ranges.1)
        .map_err(&err)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .axis_desc_style(("sans-serif", 17))
        .label_style(("sans-serif", 14))
        .light_line_style(RGBColor(240, 240, 240))
        .draw()
        .map_err(&err)?;
    Ok(chart)
}

/// Draws the series labels in a framed box.
fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
}

/// A square-ish chart over the area in km, with the source marked.
type AreaChart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Cells per side of the grid on which a figure samples the terrain.
const TERRAIN_CELLS: usize = 200;

fn area_chart<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, Shift>,
    terrain: &Terrain,
    source: Vec2,
    title: &str,
) -> Result<AreaChart<'a, 'b>> {
    let err = drawing_error("an area figure");
    let area = terrain.area();
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(50)
        .build_cartesian_2d(
            km(area.x_min_m)..km(area.x_max_m),
            km(area.y_min_m)..km(area.y_max_m),
        )
        .map_err(&err)?;
    chart
        .configure_mesh()
        .x_desc("x (km)")
        .y_desc("y (km)")
        .axis_desc_style(("sans-serif", 16))
        .label_style(("sans-serif", 13))
        .light_line_style(RGBColor(240, 240, 240))
        .draw()
        .map_err(&err)?;
    // Where the AUVs may not go for want of depth, sampled at cell centres (nothing on a
    // uniformly deep area, so such figures are unchanged).
    let (cw, ch) = (
        area.width_m() / TERRAIN_CELLS as f64,
        area.height_m() / TERRAIN_CELLS as f64,
    );
    let land: Vec<[(f64, f64); 2]> = (0..TERRAIN_CELLS)
        .flat_map(|j| (0..TERRAIN_CELLS).map(move |i| (i, j)))
        .filter_map(|(i, j)| {
            let (x, y) = (area.x_min_m + i as f64 * cw, area.y_min_m + j as f64 * ch);
            let centre = Vec2::new(x + 0.5 * cw, y + 0.5 * ch);
            (!terrain.admissible(centre)).then(|| [(km(x), km(y)), (km(x + cw), km(y + ch))])
        })
        .collect();
    if !land.is_empty() {
        let shade = RGBColor(205, 190, 160);
        chart
            .draw_series(land.into_iter().map(|c| Rectangle::new(c, shade.filled())))
            .map_err(&err)?
            .label("too shallow (land)")
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], shade.filled()));
    }
    let s = (km(source.x), km(source.y));
    let d = km(area.width_m().max(area.height_m())) / 60.0;
    chart
        .draw_series(std::iter::once(Polygon::new(
            vec![
                (s.0, s.1 + d),
                (s.0 + d, s.1),
                (s.0, s.1 - d),
                (s.0 - d, s.1),
            ],
            RGBColor(230, 180, 0).filled(),
        )))
        .map_err(&err)?
        .label("source")
        .legend(|(x, y)| {
            Polygon::new(
                vec![(x + 6, y - 6), (x + 12, y), (x + 6, y + 6), (x, y)],
                RGBColor(230, 180, 0).filled(),
            )
        });
    Ok(chart)
}

/// AUV and target trajectories over the area.
pub fn trajectories(
    records: &[ScanRecord],
    terrain: &Terrain,
    source: Vec2,
    title: &str,
    path: &Path,
) -> Result<()> {
    register_font()?;
    let err = drawing_error("the trajectory figure");
    let root = BitMapBackend::new(path, (760, 760)).into_drawing_area();
    root.fill(&WHITE).map_err(&err)?;
    let mut chart = area_chart(&root, terrain, source, title)?;
    let truth: Vec<(f64, f64)> = records
        .iter()
        .filter_map(|r| r.truth.map(|x| (km(x[0]), km(x[2]))))
        .collect();
    if !truth.is_empty() {
        chart
            .draw_series(DashedLineSeries::new(
                truth.clone(),
                8,
                5,
                BLACK.stroke_width(2),
            ))
            .map_err(&err)?
            .label("target")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], BLACK.stroke_width(2)));
        let end = *truth.last().expect("not empty");
        chart
            .draw_series(std::iter::once(Cross::new(end, 7, BLACK.stroke_width(2))))
            .map_err(&err)?;
    }
    for (i, &id) in auv_ids(records).iter().enumerate() {
        let colour = series_colour(i);
        let track: Vec<(f64, f64)> = rows(records, id)
            .map(|(_, a)| (km(a.pose.position.x), km(a.pose.position.y)))
            .collect();
        chart
            .draw_series(LineSeries::new(track.clone(), colour.stroke_width(2)))
            .map_err(&err)?
            .label(format!("AUV {id}"))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour.stroke_width(2)));
        chart
            .draw_series(
                track
                    .first()
                    .map(|&p| Rectangle::new([p, p], colour.filled()))
                    .into_iter()
                    .chain(track.first().map(|&(x, y)| {
                        let d = 0.06;
                        Rectangle::new([(x - d, y - d), (x + d, y + d)], colour.stroke_width(2))
                    })),
            )
            .map_err(&err)?;
        if let Some(&(x, y)) = track.last() {
            chart
                .draw_series(std::iter::once(TriangleMarker::new(
                    (x, y),
                    6,
                    colour.filled(),
                )))
                .map_err(&err)?;
        }
    }
    legend(&mut chart, SeriesLabelPosition::UpperLeft).map_err(&err)?;
    root.present().map_err(&err)?;
    Ok(())
}

/// One replica's particles at one scan, with the true target and the AUVs at that scan.
pub fn snapshot(
    snapshot: &Snapshot,
    record: Option<&ScanRecord>,
    terrain: &Terrain,
    source: Vec2,
    path: &Path,
) -> Result<()> {
    let area = terrain.area();
    register_font()?;
    let err = drawing_error("a posterior snapshot");
    let root = BitMapBackend::new(path, (700, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(&err)?;
    // The frame is the area: say how much of the shown sample it leaves out, so that a
    // posterior leaking out of the area cannot pass for a few scattered particles.
    let outside = snapshot
        .positions
        .iter()
        .filter(|p| !area.contains(**p))
        .count();
    let outside_percent = if snapshot.positions.is_empty() {
        0.0
    } else {
        100.0 * outside as f64 / snapshot.positions.len() as f64
    };
    let title = format!(
        "AUV {} replica, k = {}, q = {:.3}, {:.1}% outside the frame",
        snapshot.auv, snapshot.scan, snapshot.presence, outside_percent
    );
    let mut chart = area_chart(&root, terrain, source, &title)?;
    chart
        .draw_series(
            snapshot
                .positions
                .iter()
                .filter(|p| area.contains(**p))
                .map(|p| Circle::new((km(p.x), km(p.y)), 1, RGBColor(220, 30, 30).filled())),
        )
        .map_err(&err)?
        .label("particles")
        .legend(|(x, y)| Circle::new((x + 8, y), 3, RGBColor(220, 30, 30).filled()));
    if let Some(truth) = snapshot.truth {
        chart
            .draw_series(std::iter::once(Cross::new(
                (km(truth.x), km(truth.y)),
                8,
                BLUE.stroke_width(3),
            )))
            .map_err(&err)?
            .label("true target")
            .legend(|(x, y)| Cross::new((x + 8, y), 5, BLUE.stroke_width(2)));
    }
    if let Some(record) = record {
        chart
            .draw_series(record.auvs.iter().map(|a| {
                let (x, y) = (km(a.pose.position.x), km(a.pose.position.y));
                let d = 0.08;
                Rectangle::new([(x - d, y - d), (x + d, y + d)], BLACK.stroke_width(2))
            }))
            .map_err(&err)?
            .label("AUVs")
            .legend(|(x, y)| {
                Rectangle::new([(x + 3, y - 5), (x + 13, y + 5)], BLACK.stroke_width(2))
            });
    }
    legend(&mut chart, SeriesLabelPosition::UpperLeft).map_err(&err)?;
    root.present().map_err(&err)?;
    Ok(())
}

/// Fraction of runs declared by each scan, one curve per named series.
pub fn declared_fraction(
    series: &[(String, Vec<f64>)],
    scans: u64,
    title: &str,
    path: &Path,
) -> Result<()> {
    register_font()?;
    let err = drawing_error("the declared-fraction figure");
    let root = BitMapBackend::new(path, (900, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(&err)?;
    let mut chart = line_chart(
        &root,
        "the declared-fraction figure",
        title,
        (0.0..scans as f64, 0.0..1.0),
        ("scan k", "fraction of runs declared by k"),
        55,
    )?;
    for (i, (name, fraction)) in series.iter().enumerate() {
        let colour = series_colour(i);
        chart
            .draw_series(LineSeries::new(
                fraction
                    .iter()
                    .enumerate()
                    .map(|(k, &f)| ((k + 1) as f64, f)),
                colour.stroke_width(2),
            ))
            .map_err(&err)?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour.stroke_width(2)));
    }
    legend(&mut chart, SeriesLabelPosition::UpperLeft).map_err(&err)?;
    root.present().map_err(&err)?;
    Ok(())
}

/// A named curve of (setting, statistic) points; `None` where the statistic is undefined.
pub type Curve = (String, Vec<(f64, Option<f64>)>);

/// One statistic against a varied setting, a curve per series (strategy); points where
/// the statistic is undefined (`None`) break the curve and are left out.
pub fn against_setting(
    series: &[Curve],
    x_desc: &str,
    y_desc: &str,
    title: &str,
    path: &Path,
) -> Result<()> {
    register_font()?;
    let err = drawing_error("the sweep figure");
    let xs = series.iter().flat_map(|(_, p)| p.iter().map(|&(x, _)| x));
    let ys = series
        .iter()
        .flat_map(|(_, p)| p.iter().filter_map(|&(_, y)| y));
    let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    let y1 = ys.fold(0.0f64, f64::max);
    let (x0, x1) = if x0 < x1 {
        (x0, x1)
    } else {
        (x0 - 1.0, x0 + 1.0)
    };
    let pad = 0.04 * (x1 - x0);
    let y1 = if y1 > 0.0 { 1.1 * y1 } else { 1.0 };
    let root = BitMapBackend::new(path, (900, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(&err)?;
    let mut chart = line_chart(
        &root,
        "the sweep figure",
        title,
        (x0 - pad..x1 + pad, 0.0..y1),
        (x_desc, y_desc),
        60,
    )?;
    for (i, (name, points)) in series.iter().enumerate() {
        let colour = series_colour(i);
        for run in points
            .split(|(_, y)| y.is_none())
            .filter(|run| !run.is_empty())
        {
            chart
                .draw_series(LineSeries::new(
                    run.iter().map(|&(x, y)| (x, y.unwrap_or_default())),
                    colour.stroke_width(2),
                ))
                .map_err(&err)?;
        }
        chart
            .draw_series(
                points
                    .iter()
                    .filter_map(|&(x, y)| y.map(|y| Circle::new((x, y), 4, colour.filled()))),
            )
            .map_err(&err)?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour.stroke_width(2)));
    }
    legend(&mut chart, SeriesLabelPosition::UpperLeft).map_err(&err)?;
    root.present().map_err(&err)?;
    Ok(())
}
