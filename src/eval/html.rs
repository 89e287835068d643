//! `report/index.html`: the evaluation as one self-contained page — Table I, per-class
//! accuracies, the most-confused pairs, the figures inline, and how the run was made. No
//! script and nothing fetched: its content-security policy forbids both, so a browser reports
//! anything that would reach outside the file.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};

use super::{EvalReport, column, heading, per_class};
use crate::atomic;
use crate::runs::{Invocation, RunDir, Stage, read_invocations};

/// Off-diagonal cells listed per stage among the most-confused pairs.
const CONFUSED_PAIRS: usize = 10;

const STYLE: &str = "\
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:70em;padding:0 1em;color:#222}\
h1{font-size:1.6em}h2{margin-top:2em;border-bottom:1px solid #ccc}\
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:.25em .6em;text-align:right}\
th:first-child,td:first-child{text-align:left}thead th{background:#eee}\
figure{margin:1em 0}figcaption{color:#555;font-size:.9em}svg{max-width:100%;height:auto}\
pre{background:#f5f5f5;padding:1em;overflow:auto;font-size:.85em}.muted{color:#777}";

/// What the page shows, as `evaluate` has it.
pub struct Page<'a> {
    pub runs: &'a RunDir,
    pub report: &'a EvalReport,
    pub classes: &'a [String],
    /// Each stage column's confusion matrix summed over the evaluated splits.
    pub summed: &'a BTreeMap<&'static str, Vec<Vec<usize>>>,
    pub splits: &'a [u32],
}

/// Escapes text for HTML.
fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

fn percent(v: f64) -> String {
    format!("{:.1}", 100.0 * v)
}

/// An SVG file of the report as an inline figure, or nothing where it was not drawn.
fn figure(path: &Path, caption: &str) -> Result<String> {
    if !path.is_file() {
        return Ok(String::new());
    }
    let svg =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let start = svg
        .find("<svg")
        .with_context(|| format!("{} is not an SVG image", path.display()))?;
    Ok(format!(
        "<figure>{}<figcaption>{}</figcaption></figure>\n",
        &svg[start..],
        escape(caption)
    ))
}

/// The stage columns evaluated, in Table I's order.
fn columns(report: &EvalReport) -> Vec<&'static str> {
    Stage::ALL
        .iter()
        .map(|&s| column(s))
        .filter(|c| report.mean.contains_key(c))
        .collect()
}

fn table_one(report: &EvalReport) -> String {
    let columns = columns(report);
    let mut s = String::from("<table><thead><tr><th>split</th>");
    for c in &columns {
        let _ = write!(s, "<th>{}</th>", heading(c));
    }
    s.push_str("</tr></thead><tbody>");
    for r in &report.splits {
        let _ = write!(s, "<tr><td>{}</td>", r.split);
        for c in &columns {
            let cell = r.accuracy.get(c).map_or("–".into(), |&v| percent(v));
            let _ = write!(s, "<td>{cell}</td>");
        }
        s.push_str("</tr>");
    }
    s.push_str("<tr><th>mean ± std</th>");
    for c in &columns {
        let _ = write!(
            s,
            "<th>{} ± {}</th>",
            percent(report.mean[c]),
            percent(report.std[c])
        );
    }
    s.push_str("</tr></tbody></table>\n");
    let _ = writeln!(
        s,
        "<p class=\"muted\">Test accuracy in percent; std is the {} standard deviation over the splits.</p>",
        report.std_definition
    );
    s
}

fn per_class_table(page: &Page) -> String {
    let columns: Vec<(&str, Vec<Option<f64>>)> = columns(page.report)
        .into_iter()
        .filter_map(|c| page.summed.get(c).map(|m| (c, per_class(m))))
        .collect();
    let mut s = String::from("<table><thead><tr><th>class</th>");
    for (c, _) in &columns {
        let _ = write!(s, "<th>{}</th>", heading(c));
    }
    s.push_str("</tr></thead><tbody>");
    for (i, class) in page.classes.iter().enumerate() {
        let _ = write!(s, "<tr><td>{}</td>", escape(class));
        for (_, accuracy) in &columns {
            let cell = accuracy[i].map_or("–".into(), percent);
            let _ = write!(s, "<td>{cell}</td>");
        }
        s.push_str("</tr>");
    }
    s.push_str("</tbody></table>\n");
    s
}

/// Per stage, the largest off-diagonal cells of the summed confusion matrix.
fn confused_pairs(page: &Page) -> String {
    let mut s = String::new();
    for c in columns(page.report) {
        let Some(matrix) = page.summed.get(c) else {
            continue;
        };
        let mut pairs: Vec<(usize, usize, usize)> = matrix
            .iter()
            .enumerate()
            .flat_map(|(i, row)| {
                row.iter()
                    .enumerate()
                    .filter(move |&(j, &n)| j != i && n > 0)
                    .map(move |(j, &n)| (i, j, n))
            })
            .collect();
        pairs.sort_by(|a, b| b.2.cmp(&a.2).then((a.0, a.1).cmp(&(b.0, b.1))));
        let _ = write!(s, "<h3>{}</h3>", heading(c));
        if pairs.is_empty() {
            s.push_str("<p>No test sample was misclassified.</p>\n");
            continue;
        }
        s.push_str(
            "<table><thead><tr><th>class</th><th>taken for</th><th>samples</th><th>% of the class</th></tr></thead><tbody>",
        );
        for &(i, j, n) in pairs.iter().take(CONFUSED_PAIRS) {
            let total: usize = matrix[i].iter().sum();
            let _ = write!(
                s,
                "<tr><td>{}</td><td>{}</td><td>{n}</td><td>{}</td></tr>",
                escape(&page.classes[i]),
                escape(&page.classes[j]),
                percent(n as f64 / total as f64)
            );
        }
        s.push_str("</tbody></table>\n");
    }
    s
}

/// The `train` invocations that trained the evaluated splits, newest first, and the
/// checkpoints read.
fn provenance(page: &Page, invocations: &[Invocation]) -> String {
    let mut s = String::new();
    let relevant: Vec<&Invocation> = invocations
        .iter()
        .rev()
        .filter(|i| i.splits.iter().any(|split| page.splits.contains(split)))
        .collect();
    if relevant.is_empty() {
        let _ = writeln!(
            s,
            "<p>{} records no <code>train</code> run of these splits.</p>",
            escape(&page.runs.run_record().display().to_string())
        );
    }
    for i in relevant {
        let splits: Vec<String> = i.splits.iter().map(u32::to_string).collect();
        let _ = write!(
            s,
            "<table><tbody>\
             <tr><td>command</td><td><code>{}</code></td></tr>\
             <tr><td>splits</td><td>{}</td></tr>\
             <tr><td>status</td><td>{}</td></tr>\
             <tr><td>started / ended (UTC)</td><td>{} / {}</td></tr>\
             <tr><td>rcfusion</td><td>{} (commit {})</td></tr>\
             <tr><td>machine</td><td>{}: {}, {} threads</td></tr>\
             <tr><td>backend</td><td>{} on {}</td></tr>\
             <tr><td>config digest</td><td><code>{}</code></td></tr>\
             </tbody></table>\
             <details><summary>config</summary><pre>{}</pre></details>",
            escape(&i.command.join(" ")),
            splits.join(", "),
            escape(&i.status),
            escape(&i.started),
            escape(i.ended.as_deref().unwrap_or("–")),
            escape(&i.version),
            escape(&i.commit),
            escape(&i.host),
            escape(&i.cpu),
            i.threads,
            escape(&i.backend),
            escape(&i.devices.join(", ")),
            escape(&i.config_digest),
            escape(&i.config),
        );
        s.push('\n');
    }
    s.push_str(
        "<h3>Checkpoints read</h3><table><thead><tr><th>split</th><th>stage</th><th>file</th><th>commit</th><th>config digest</th></tr></thead><tbody>",
    );
    for c in &page.report.checkpoints {
        let _ = write!(
            s,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td><code>{}</code></td></tr>",
            c.split,
            c.stage,
            escape(&c.path),
            escape(c.commit.as_deref().unwrap_or("–")),
            escape(c.config_digest.as_deref().unwrap_or("–"))
        );
    }
    s.push_str("</tbody></table>\n");
    s
}

/// Writes `report/index.html` from the report and the figures already in the run folder.
pub fn write(page: &Page) -> Result<()> {
    let runs = page.runs;
    let dir = runs.report_dir();
    let over = match page.splits {
        [one] => format!("split {one}"),
        _ => format!("{} splits", page.splits.len()),
    };
    let mut body = String::new();
    let _ = write!(
        body,
        "<h1>RCFusion evaluation</h1><p>{} · {over} · {} classes</p>\n<h2>Test accuracy (Table I)</h2>\n{}",
        escape(&runs.root().display().to_string()),
        page.classes.len(),
        table_one(page.report)
    );
    body.push_str("<h2>Per-class accuracy</h2>\n");
    body.push_str(&figure(
        &dir.join("per_class.svg"),
        &format!("Per-class test accuracy, {over}"),
    )?);
    body.push_str(&per_class_table(page));
    body.push_str("<h2>Most-confused pairs</h2>\n");
    body.push_str(&confused_pairs(page));
    for c in columns(page.report) {
        body.push_str(&figure(
            &dir.join(format!("confusion_{c}.svg")),
            &format!("{} confusion matrix, {over}", heading(c)),
        )?);
    }
    body.push_str("<h2>Training curves and t-SNE</h2>\n");
    for &split in page.splits {
        let split_dir = runs.split_report_dir(split);
        let _ = write!(body, "<h3>Split {split}</h3>");
        body.push_str(&figure(
            &split_dir.join("curves.svg"),
            &format!("Training curves, split {split}"),
        )?);
        for c in columns(page.report) {
            body.push_str(&figure(
                &split_dir.join(format!("tsne_{c}.svg")),
                &format!("t-SNE of the {} test features, split {split}", heading(c)),
            )?);
        }
    }
    body.push_str("<h2>How the run was made</h2>\n");
    let invocations = read_invocations(&runs.run_record())?;
    body.push_str(&provenance(page, &invocations));
    let html = format!(
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; style-src 'unsafe-inline'\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>RCFusion evaluation, {over}</title><style>{STYLE}</style></head>\n<body>\n{body}</body></html>\n"
    );
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    atomic::write(&dir.join("index.html"), html.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::escape;

    #[test]
    fn text_is_escaped_for_html() {
        assert_eq!(
            escape("<a href=\"x\">&'"),
            "&lt;a href=&quot;x&quot;&gt;&amp;&#39;"
        );
    }
}
