//! One row of metrics: name to value. A non-finite value is written as JSON's `null`, and
//! [`parse_row`] reads `null` back as NaN, so that a run which logged one still resumes.

use std::collections::BTreeMap;

pub type Row = BTreeMap<String, f64>;

/// A metrics row from its JSON line (`null` as NaN).
pub fn parse_row(line: &str) -> std::result::Result<Row, serde_json::Error> {
    let raw: BTreeMap<String, Option<f64>> = serde_json::from_str(line)?;
    Ok(raw.into_iter().map(|(k, v)| (k, v.unwrap_or(f64::NAN))).collect())
}
