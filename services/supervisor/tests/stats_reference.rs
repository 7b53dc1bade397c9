//! cotbus's statistics against values scipy computed on the same inputs
//! (fixtures/make_stats_reference.py): agreement to 1e-6.

use cotbus_supervisor::stats::{anova_two_way, paired, spearman};
use serde_json::Value;

fn close(got: f64, want: f64, what: &str) {
    let tol = 1e-6 * want.abs().max(1.0);
    assert!((got - want).abs() <= tol, "{what}: got {got}, scipy {want}");
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn reference() -> Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/stats_reference.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn paired_tests_agree_with_scipy() {
    let r = reference();
    for case in r["paired"].as_array().unwrap() {
        let label = case["label"].as_str().unwrap();
        let p = paired(&floats(&case["clean"]), &floats(&case["cond"]));
        close(p.t, case["t"].as_f64().unwrap(), &format!("{label} t"));
        close(p.p_one_sided, case["p_one_sided"].as_f64().unwrap(), &format!("{label} p"));
        close(p.cohens_d, case["cohens_d"].as_f64().unwrap(), &format!("{label} d"));
        let ci = floats(&case["ci95"]);
        close(p.ci95[0], ci[0], &format!("{label} ci low"));
        close(p.ci95[1], ci[1], &format!("{label} ci high"));
        close(p.wilcoxon_statistic, case["wilcoxon_statistic"].as_f64().unwrap(), &format!("{label} W"));
        close(p.wilcoxon_p, case["wilcoxon_p"].as_f64().unwrap(), &format!("{label} Wilcoxon p"));
    }
}

#[test]
fn spearman_and_anova_agree_with_scipy() {
    let r = reference();
    for case in r["spearman"].as_array().unwrap() {
        let (rho, p) = spearman(&floats(&case["x"]), &floats(&case["y"]));
        close(rho, case["rho"].as_f64().unwrap(), "rho");
        close(p, case["p"].as_f64().unwrap(), "spearman p");
    }
    let case = &r["anova"][0];
    let y: Vec<Vec<Vec<f64>>> =
        case["y"].as_array().unwrap().iter().map(|a| a.as_array().unwrap().iter().map(floats).collect()).collect();
    let t = anova_two_way(&y).unwrap();
    for (name, e) in [("a", t.a), ("b", t.b), ("ab", t.ab)] {
        close(e.ss, case[name]["ss"].as_f64().unwrap(), &format!("{name} ss"));
        close(e.f, case[name]["f"].as_f64().unwrap(), &format!("{name} F"));
        close(e.p, case[name]["p"].as_f64().unwrap(), &format!("{name} p"));
    }
    close(t.error_ss, case["error"]["ss"].as_f64().unwrap(), "error ss");
}
