//! The machine a figure was measured on, as `lscpu` names it: the CPU model with its family
//! and model numbers (two parts that `lscpu` calls "AMD EPYC" can be Zen 1 or Zen 5), so that
//! every timing the runner writes says where it was taken.

/// `"<model name> (family F model M)"` from `/proc/cpuinfo`, or `"unknown CPU"` where it
/// cannot be read (not Linux, no such fields).
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| parse_cpuinfo(&t))
        .unwrap_or_else(|| "unknown CPU".into())
}

/// The first processor's model name, family and model.
pub fn parse_cpuinfo(text: &str) -> Option<String> {
    let field = |key: &str| {
        text.lines().find_map(|l| {
            let (k, v) = l.split_once(':')?;
            (k.trim() == key).then(|| v.trim().to_string())
        })
    };
    let name = field("model name")?;
    Some(match (field("cpu family"), field("model")) {
        (Some(f), Some(m)) => format!("{name} (family {f} model {m})"),
        _ => name,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_first_processors_name_family_and_model() {
        let t = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\nmodel\t\t: 1\n\
                 model name\t: AMD EPYC Processor\nstepping\t: 2\n\nprocessor\t: 1\n\
                 cpu family\t: 99\nmodel\t\t: 9\nmodel name\t: other\n";
        assert_eq!(
            parse_cpuinfo(t).as_deref(),
            Some("AMD EPYC Processor (family 23 model 1)")
        );
        assert_eq!(
            parse_cpuinfo("model name : X\n").as_deref(),
            Some("X"),
            "no family or model: the name alone"
        );
        assert_eq!(parse_cpuinfo("processor : 0\n"), None);
    }
}
