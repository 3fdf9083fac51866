//! Writing the experiment report: one HTML page, and per table a CSV of ours, a CSV of the
//! paper's and a Markdown file with both; Figure 5 as SVG. Every cell is escaped for its
//! format (HTML entities; Markdown pipes and HTML; CSV quoting and spreadsheet formulas).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::report::{Panel, Report, Table};
use super::ExperimentError;

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// A CSV field: quoted when it must be, and a text starting like a spreadsheet formula made
/// inert with a leading `'`.
fn csv_field(s: &str) -> String {
    let formula = s.starts_with(['=', '+', '-', '@', '\t', '\r']) && s.parse::<f64>().is_err();
    let s = if formula { format!("'{s}") } else { s.to_string() };
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

fn csv(columns: &[String], rows: &[Vec<String>]) -> String {
    let mut out = String::new();
    for r in std::iter::once(columns).chain(rows.iter().map(Vec::as_slice)) {
        out.push_str(&r.iter().map(|c| csv_field(c)).collect::<Vec<_>>().join(","));
        out.push('\n');
    }
    out
}

/// A Markdown table cell: HTML and control characters escaped, and what Markdown would make a
/// link, an image, a code span or a column break (`[ ] ! ` |`) taken literally.
fn md_cell(s: &str) -> String {
    let s = dycot_interface::text::escape_controls(&esc(s).replace(['\n', '\r'], " "), false);
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        if matches!(c, '|' | '[' | ']' | '!' | '`') {
            out.push('\\');
        }
        out.push(c);
    }
    out
}

fn markdown(columns: &[String], rows: &[Vec<String>]) -> String {
    let mut out = format!(
        "| {} |\n|{}\n",
        columns.iter().map(|c| md_cell(c)).collect::<Vec<_>>().join(" | "),
        " --- |".repeat(columns.len())
    );
    for r in rows {
        let _ = writeln!(out, "| {} |", r.iter().map(|c| md_cell(c)).collect::<Vec<_>>().join(" | "));
    }
    out
}

fn html_table(columns: &[String], rows: &[Vec<String>]) -> String {
    let mut s = String::from("<table><tr>");
    for c in columns {
        let _ = write!(s, "<th>{}</th>", esc(c));
    }
    s.push_str("</tr>");
    for r in rows {
        s.push_str("<tr>");
        for c in r {
            let _ = write!(s, "<td>{}</td>", esc(c));
        }
        s.push_str("</tr>");
    }
    if rows.is_empty() {
        let _ = write!(s, "<tr><td colspan=\"{}\">no finished cell of this kind</td></tr>", columns.len());
    }
    s.push_str("</table>");
    s
}

/// `table`'s Markdown: ours, then the paper's.
pub fn table_markdown(t: &Table) -> String {
    format!(
        "### {}\n\nOurs: {}\n\n{}\nThe paper: {}\n\n{}",
        md_cell(&t.title),
        md_cell(&t.ours_note),
        markdown(&t.columns, &t.rows),
        md_cell(&t.paper_note),
        markdown(&t.paper_columns, &t.paper_rows)
    )
}

/// Quartiles by linear interpolation of sorted `v` (non-empty).
fn quantile(v: &[f64], q: f64) -> f64 {
    let pos = q * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

/// Figure 5: per env, a box (quartiles, median, whiskers at min and max) and the points of each
/// method's candidates' final fitness.
pub fn figure5(panels: &[Panel]) -> String {
    let (pw, h, top, bottom) = (220.0, 260.0, 30.0, 40.0);
    let w = pw * panels.len().max(1) as f64;
    let mut s = format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"11\">");
    for (p, Panel { env, groups }) in panels.iter().enumerate() {
        let x0 = p as f64 * pw;
        let all: Vec<f64> = groups.iter().flat_map(|g| g.1.iter().copied()).filter(|v| v.is_finite()).collect();
        let (lo, hi) = match (all.iter().copied().reduce(f64::min), all.iter().copied().reduce(f64::max)) {
            (Some(a), Some(b)) if b > a => (a, b),
            (Some(a), _) => (a - 1.0, a + 1.0),
            _ => (0.0, 1.0),
        };
        let y = |v: f64| top + (h - top - bottom) * (1.0 - (v - lo) / (hi - lo));
        let _ = write!(s, "<text x=\"{}\" y=\"16\" text-anchor=\"middle\">{}</text>", x0 + pw / 2.0, esc(env));
        let _ = write!(
            s,
            "<text x=\"{}\" y=\"{}\">{}</text><text x=\"{}\" y=\"{}\">{}</text>",
            x0 + 4.0,
            y(hi) + 4.0,
            format_args!("{hi:.0}"),
            x0 + 4.0,
            y(lo),
            format_args!("{lo:.0}")
        );
        for (g, (name, values)) in groups.iter().enumerate() {
            let cx = x0 + 70.0 + g as f64 * 90.0;
            let color = if g == 0 { "#1f77b4" } else { "#ff7f0e" };
            let _ = write!(
                s,
                "<text x=\"{cx}\" y=\"{}\" text-anchor=\"middle\">{} (N={})</text>",
                h - 12.0,
                esc(name),
                values.len()
            );
            let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
            if v.is_empty() {
                continue;
            }
            v.sort_by(f64::total_cmp);
            let (q1, q2, q3) = (quantile(&v, 0.25), quantile(&v, 0.5), quantile(&v, 0.75));
            let _ = write!(
                s,
                "<line x1=\"{cx}\" x2=\"{cx}\" y1=\"{:.1}\" y2=\"{:.1}\" stroke=\"{color}\"/><rect x=\"{:.1}\" y=\"{:.1}\" width=\"36\" height=\"{:.1}\" fill=\"none\" stroke=\"{color}\"/><line x1=\"{:.1}\" x2=\"{:.1}\" y1=\"{:.1}\" y2=\"{:.1}\" stroke=\"{color}\" stroke-width=\"2\"/>",
                y(v[0]),
                y(v[v.len() - 1]),
                cx - 18.0,
                y(q3),
                (y(q1) - y(q3)).max(1.0),
                cx - 18.0,
                cx + 18.0,
                y(q2),
                y(q2)
            );
            for (i, x) in v.iter().enumerate() {
                let jitter = ((i * 7919) % 13) as f64 - 6.0;
                let _ = write!(
                    s,
                    "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"2.5\" fill=\"{color}\" fill-opacity=\"0.6\"/>",
                    cx + 26.0 + jitter,
                    y(*x)
                );
            }
        }
    }
    s.push_str("</svg>");
    s
}

/// Writes the report into `dir/report/`; returns the files written.
pub fn write(dir: &Path, r: &Report) -> Result<Vec<PathBuf>, ExperimentError> {
    let root = dycot_interface::files::Dir::open(dir)
        .map_err(|e| ExperimentError::Directory(format!("{}: {e}", dir.display())))?;
    let out = root.sub("report", 0o755).map_err(|e| {
        ExperimentError::Directory(format!("{}: {e} (a link or a file stands there?)", dir.join("report").display()))
    })?;
    let mut written = Vec::new();
    let mut put = |name: &str, text: &str| -> Result<(), ExperimentError> {
        out.write_replacing(Path::new(name), text.as_bytes(), 0o644).map_err(|error| ExperimentError::Io {
            what: format!("writing {}", out.path().join(name).display()),
            error,
        })?;
        written.push(out.path().join(name));
        Ok(())
    };
    let mut page = String::from(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>DyCoT-RE experiment</title><style>body{font-family:sans-serif;margin:2em;max-width:1400px}table{border-collapse:collapse;margin:.5em 0 1.5em}td,th{border:1px solid #ccc;padding:2px 6px;font-size:13px}th{background:#eee}.pair{display:flex;gap:2em;flex-wrap:wrap}.note{color:#555;font-size:12px;max-width:640px}</style></head><body><h1>DyCoT-RE experiment</h1>",
    );
    if !r.missing.is_empty() {
        let _ = write!(page, "<p>Not finished (left out): {}</p>", esc(&r.missing.join(", ")));
    }
    let svg = figure5(&r.figure5);
    put("figure5.svg", &svg)?;
    let mut md = String::from("# DyCoT-RE experiment\n\n");
    for t in &r.tables {
        put(&format!("{}.csv", t.id), &csv(&t.columns, &t.rows))?;
        put(&format!("{}.paper.csv", t.id), &csv(&t.paper_columns, &t.paper_rows))?;
        let tm = table_markdown(t);
        put(&format!("{}.md", t.id), &tm)?;
        md.push_str(&tm);
        md.push('\n');
        let _ = write!(
            page,
            "<h2>{}</h2><div class=\"pair\"><div><h3>This project</h3><p class=\"note\">{}</p>{}</div><div><h3>The paper</h3><p class=\"note\">{}</p>{}</div></div>",
            esc(&t.title),
            esc(&t.ours_note),
            html_table(&t.columns, &t.rows),
            esc(&t.paper_note),
            html_table(&t.paper_columns, &t.paper_rows)
        );
        if t.id == "table1" {
            let _ = write!(
                page,
                "<h2>Figure 5: final fitness of every trained candidate, dycot against zero-shot</h2>{svg}"
            );
        }
    }
    page.push_str("</body></html>");
    put("tables.md", &md)?;
    put("index.html", &page)?;
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_are_escaped_for_each_format() {
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("=HYPERLINK(\"x\")"), "\"'=HYPERLINK(\"\"x\"\")\"");
        assert_eq!(csv_field("-53.01"), "-53.01");
        assert_eq!(csv_field("-collision"), "'-collision");
        assert_eq!(md_cell("a|b<script>"), "a\\|b&lt;script&gt;");
        assert_eq!(md_cell("![x](http://e/)"), "\\!\\[x\\](http://e/)");
        assert!(!md_cell("a\u{1b}[2Jb").contains('\u{1b}'));
        let t = html_table(&["<b>".into()], &[vec!["</td><script>alert(1)</script>".into()]]);
        assert!(!t.contains("<script>") && t.contains("&lt;/td&gt;&lt;script&gt;"), "{t}");
    }

    #[test]
    fn figure5_draws_a_box_per_group() {
        let svg = figure5(&[Panel {
            env: "cartpole".into(),
            groups: vec![("dycot".into(), vec![1.0, 2.0, 3.0, 500.0]), ("zero-shot".into(), vec![])],
        }]);
        assert_eq!(svg.matches("<rect").count(), 1);
        assert_eq!(svg.matches("<circle").count(), 4);
        assert!(svg.contains("zero-shot (N=0)"));
    }
}
