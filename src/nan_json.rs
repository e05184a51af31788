//! Serde for f64 values that may be NaN (a metric that diverged, a structure before its first
//! discovery): JSON writes NaN as `null`, and these read `null` back as NaN. Use them with
//! `#[serde(with = "crate::nan_json::vec")]` or `"crate::nan_json::map"`.

/// A `Vec<f64>`.
pub mod vec {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        v.iter().map(|x| x.is_finite().then_some(*x)).collect::<Vec<Option<f64>>>().serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        Ok(Vec::<Option<f64>>::deserialize(d)?.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
    }
}

/// A `BTreeMap<String, f64>` (a metrics row).
pub mod map {
    use std::collections::BTreeMap;

    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(m: &BTreeMap<String, f64>, s: S) -> Result<S::Ok, S::Error> {
        m.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<String, f64>, D::Error> {
        let raw = BTreeMap::<String, Option<f64>>::deserialize(d)?;
        Ok(raw.into_iter().map(|(k, v)| (k, v.unwrap_or(f64::NAN))).collect())
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    #[derive(serde::Serialize, serde::Deserialize)]
    struct Both {
        #[serde(with = "super::vec")]
        v: Vec<f64>,
        #[serde(with = "super::map")]
        m: BTreeMap<String, f64>,
    }

    #[test]
    fn nan_goes_out_as_null_and_comes_back_as_nan() {
        let both = Both { v: vec![1.5, f64::NAN], m: BTreeMap::from([("a".into(), f64::NAN), ("b".into(), 2.0)]) };
        let text = serde_json::to_string(&both).unwrap();
        assert_eq!(text, r#"{"v":[1.5,null],"m":{"a":null,"b":2.0}}"#);
        let back: Both = serde_json::from_str(&text).unwrap();
        assert!(back.v[0] == 1.5 && back.v[1].is_nan() && back.m["a"].is_nan() && back.m["b"] == 2.0);
    }
}
