//! Experiment results: per-method statistics over trials, printed as a
//! human-readable table followed by the JSON line of `docs/contracts.md`:
//! `{"experiment", "x_name", "unit", "trials", "rows": [{"x", "<method>": {"mean", "std", "median"}}]}`.

use serde_json::{json, Map, Value};

/// Mean, standard deviation and median of one method at one x.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stats {
    pub mean: f64,
    pub std: f64,
    pub median: f64,
    /// Trials that produced a value (failures are counted, not averaged).
    pub count: usize,
}

impl Stats {
    /// Statistics of the finite values; failures (non-finite) are excluded
    /// and visible through `count`.
    pub fn of(values: &[f64]) -> Stats {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return Stats {
                mean: f64::NAN,
                std: f64::NAN,
                median: f64::NAN,
                count: 0,
            };
        }
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
        v.sort_by(|a, b| a.total_cmp(b));
        let median = if v.len() % 2 == 1 {
            v[v.len() / 2]
        } else {
            0.5 * (v[v.len() / 2 - 1] + v[v.len() / 2])
        };
        Stats {
            mean,
            std: var.sqrt(),
            median,
            count: v.len(),
        }
    }
}

/// One row: the swept value and each method's statistics, in method order.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub x: f64,
    pub methods: Vec<(String, Stats)>,
}

/// A whole experiment.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub experiment: String,
    pub x_name: String,
    pub unit: String,
    pub trials: usize,
    pub rows: Vec<Row>,
}

impl Report {
    /// The JSON object of `docs/contracts.md`. Non-finite numbers become `null`.
    pub fn to_json(&self) -> Value {
        let num = |x: f64| if x.is_finite() { json!(x) } else { Value::Null };
        let rows: Vec<Value> = self
            .rows
            .iter()
            .map(|r| {
                let mut m = Map::new();
                m.insert("x".into(), num(r.x));
                for (name, s) in &r.methods {
                    m.insert(
                        name.clone(),
                        json!({"mean": num(s.mean), "std": num(s.std), "median": num(s.median), "count": s.count}),
                    );
                }
                Value::Object(m)
            })
            .collect();
        json!({
            "experiment": self.experiment,
            "x_name": self.x_name,
            "unit": self.unit,
            "trials": self.trials,
            "rows": rows,
        })
    }

    /// A table: one line per x, `mean ± std (median)` per method.
    pub fn to_table(&self) -> String {
        let mut out = String::new();
        let names: Vec<&str> = self
            .rows
            .first()
            .map(|r| r.methods.iter().map(|(n, _)| n.as_str()).collect())
            .unwrap_or_default();
        out.push_str(&format!(
            "experiment {}: error in {} over {} trials, mean ± std (median)\n",
            self.experiment, self.unit, self.trials
        ));
        out.push_str(&format!("{:>12}", self.x_name));
        for n in &names {
            out.push_str(&format!(" {:>26}", n));
        }
        out.push('\n');
        for r in &self.rows {
            out.push_str(&format!("{:>12.4}", r.x));
            for (_, s) in &r.methods {
                let cell = format!("{:.4} ± {:.4} ({:.4})", s.mean, s.std, s.median);
                out.push_str(&format!(" {:>26}", cell));
            }
            out.push('\n');
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_of_values() {
        let s = Stats::of(&[1.0, 2.0, 3.0, f64::NAN]);
        assert_eq!(s.count, 3);
        assert!((s.mean - 2.0).abs() < 1e-12);
        assert!((s.median - 2.0).abs() < 1e-12);
        assert!((s.std - (2.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(Stats::of(&[]).count, 0);
    }

    #[test]
    fn json_has_the_contract_keys() {
        let r = Report {
            experiment: "rotation".into(),
            x_name: "noise_px".into(),
            unit: "deg".into(),
            trials: 2,
            rows: vec![Row {
                x: 1.0,
                methods: vec![("sphere".into(), Stats::of(&[0.1, 0.2]))],
            }],
        };
        let j = r.to_json();
        assert_eq!(j["experiment"], "rotation");
        assert_eq!(j["unit"], "deg");
        assert_eq!(j["rows"][0]["x"], 1.0);
        assert!((j["rows"][0]["sphere"]["mean"].as_f64().unwrap() - 0.15).abs() < 1e-12);
        assert!(r.to_table().contains("sphere"));
    }
}
