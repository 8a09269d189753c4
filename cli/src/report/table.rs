//! One table type for every `maskrl report` table, rendered as aligned text, Markdown or CSV.

use std::fmt::Write as _;

/// How a table is printed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Format {
    /// Columns padded to their widest cell; a significant cell ends in `*`.
    Text,
    /// A GitHub table; a significant cell is bold.
    Markdown,
    /// RFC 4180 comma-separated values; marks are left to the caller's columns.
    Csv,
}

/// A cell: its text and whether it is marked significant.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Cell {
    pub(crate) text: String,
    pub(crate) significant: bool,
}

impl Cell {
    pub(crate) fn plain(text: impl Into<String>) -> Self {
        Self {
            text: text.into(),
            significant: false,
        }
    }

    pub(crate) fn marked(text: impl Into<String>, significant: bool) -> Self {
        Self {
            text: text.into(),
            significant,
        }
    }
}

impl From<&str> for Cell {
    fn from(text: &str) -> Self {
        Cell::plain(text)
    }
}

impl From<String> for Cell {
    fn from(text: String) -> Self {
        Cell::plain(text)
    }
}

/// A titled table with notes under it. The first column is left-aligned, the others right.
#[derive(Clone, Debug, Default)]
pub(crate) struct Table {
    pub(crate) title: String,
    pub(crate) header: Vec<String>,
    pub(crate) rows: Vec<Vec<Cell>>,
    pub(crate) notes: Vec<String>,
}

impl Table {
    pub(crate) fn new(title: impl Into<String>, header: Vec<String>) -> Self {
        Self {
            title: title.into(),
            header,
            ..Self::default()
        }
    }

    pub(crate) fn render(&self, format: Format) -> String {
        match format {
            Format::Text => self.text(),
            Format::Markdown => self.markdown(),
            Format::Csv => self.csv(),
        }
    }

    fn text(&self) -> String {
        let cells: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|row| {
                row.iter()
                    .map(|c| {
                        if c.significant {
                            format!("{}*", c.text)
                        } else {
                            c.text.clone()
                        }
                    })
                    .collect()
            })
            .collect();
        let mut widths: Vec<usize> = self.header.iter().map(|h| h.chars().count()).collect();
        for row in &cells {
            for (i, c) in row.iter().enumerate() {
                widths[i] = widths[i].max(c.chars().count());
            }
        }
        let line = |row: &[String]| {
            let mut s = String::new();
            for (i, c) in row.iter().enumerate() {
                let pad = " ".repeat(widths[i] - c.chars().count());
                match i {
                    0 => write!(s, "{c}{pad}"),
                    _ => write!(s, "  {pad}{c}"),
                }
                .expect("writing to a String");
            }
            s.trim_end().to_owned()
        };
        let mut out = format!("{}\n{}\n", self.title, line(&self.header));
        for row in &cells {
            out.push_str(&line(row));
            out.push('\n');
        }
        for n in &self.notes {
            writeln!(out, "  {n}").expect("writing to a String");
        }
        out
    }

    fn markdown(&self) -> String {
        let mut out = format!("**{}**\n\n", self.title);
        let row_line = |cells: Vec<String>| format!("| {} |\n", cells.join(" | "));
        out.push_str(&row_line(self.header.clone()));
        let rule: Vec<String> = (0..self.header.len())
            .map(|i| if i == 0 { "---" } else { "---:" }.to_owned())
            .collect();
        out.push_str(&row_line(rule));
        for row in &self.rows {
            let cells = row
                .iter()
                .map(|c| {
                    let text = c.text.replace('|', "\\|");
                    if c.significant {
                        format!("**{text}**")
                    } else {
                        text
                    }
                })
                .collect();
            out.push_str(&row_line(cells));
        }
        if !self.notes.is_empty() {
            out.push('\n');
            for n in &self.notes {
                writeln!(out, "{n}  ").expect("writing to a String");
            }
        }
        out
    }

    /// The header and rows only: the title and notes are for people.
    fn csv(&self) -> String {
        let field = |s: &str| {
            if s.contains([',', '"', '\n']) {
                format!("\"{}\"", s.replace('"', "\"\""))
            } else {
                s.to_owned()
            }
        };
        let mut out = String::new();
        let header: Vec<String> = self.header.iter().map(|h| field(h)).collect();
        writeln!(out, "{}", header.join(",")).expect("writing to a String");
        for row in &self.rows {
            let cells: Vec<String> = row.iter().map(|c| field(&c.text)).collect();
            writeln!(out, "{}", cells.join(",")).expect("writing to a String");
        }
        out
    }
}

/// The appendix's p-value style: two significant decimals, a signed two-digit exponent
/// (`3.48e-10`, `1.52e-01`).
pub(crate) fn p_value(p: f64) -> String {
    if p == 0.0 {
        return "0".to_owned();
    }
    let s = format!("{p:.2e}");
    let (mantissa, exp) = s.split_once('e').expect("`{:e}` always writes an exponent");
    let exp: i32 = exp.parse().expect("`{:e}` writes an integer exponent");
    let sign = if exp < 0 { '-' } else { '+' };
    format!("{mantissa}e{sign}{:02}", exp.abs())
}

/// `mean ± std` over seeds (sample std, n − 1); the mean alone for one seed.
pub(crate) fn mean_std(values: &[f64], decimals: usize) -> String {
    match mean_and_std(values) {
        None => "-".to_owned(),
        Some((mean, None)) => format!("{mean:.decimals$}"),
        Some((mean, Some(sd))) => format!("{mean:.decimals$} ± {sd:.decimals$}"),
    }
}

/// The mean and, for two or more values, the sample standard deviation.
pub(crate) fn mean_and_std(values: &[f64]) -> Option<(f64, Option<f64>)> {
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let sd = (values.len() >= 2).then(|| {
        let ss: f64 = values.iter().map(|v| (v - mean).powi(2)).sum();
        (ss / (n - 1.0)).sqrt()
    });
    Some((mean, sd))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Table {
        let mut t = Table::new("T", vec!["method".into(), "p".into()]);
        t.rows
            .push(vec![Cell::plain("ppo"), Cell::marked("1.00e-03", true)]);
        t.rows
            .push(vec![Cell::plain("mask-ri, x"), Cell::plain("n/a")]);
        t.notes.push("a note".into());
        t
    }

    #[test]
    fn text_aligns_and_marks() {
        let got = sample().render(Format::Text);
        let want =
            "T\nmethod              p\nppo         1.00e-03*\nmask-ri, x        n/a\n  a note\n";
        assert_eq!(got, want);
    }

    #[test]
    fn markdown_bolds_and_csv_quotes() {
        let md = sample().render(Format::Markdown);
        assert!(md.contains("| ppo | **1.00e-03** |\n"), "{md}");
        assert!(md.contains("| --- | ---: |\n"), "{md}");
        let csv = sample().render(Format::Csv);
        assert_eq!(csv, "method,p\nppo,1.00e-03\n\"mask-ri, x\",n/a\n");
    }

    #[test]
    fn p_values_print_like_the_appendix() {
        assert_eq!(p_value(3.48e-10), "3.48e-10");
        assert_eq!(p_value(0.152), "1.52e-01");
        assert_eq!(p_value(0.8), "8.00e-01");
        assert_eq!(p_value(1.0), "1.00e+00");
        assert_eq!(p_value(0.0), "0");
    }

    #[test]
    fn one_seed_has_no_std() {
        assert_eq!(mean_std(&[2.0], 2), "2.00");
        assert_eq!(mean_std(&[1.0, 3.0], 1), "2.0 ± 1.4");
        assert_eq!(mean_std(&[], 1), "-");
    }
}
