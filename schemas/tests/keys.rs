//! Key layout: builders, parser, names, selectors.

use proptest::prelude::*;
use temu_schemas::keys::{self, KeyError, NameProblem, RobotId, Topic};
use temu_schemas::Stream;

fn robot(s: &str) -> RobotId {
    RobotId::new(s).unwrap()
}

/// Zenoh key-expression matching for the subset our selectors use: `*` is one
/// chunk, `**` zero or more chunks, and neither matches a verbatim chunk
/// (one starting with `@`). Enough to check that our selectors select what
/// they claim; sub-chunk `$*` is not used by them.
fn matches(selector: &str, key: &str) -> bool {
    fn go(s: &[&str], k: &[&str]) -> bool {
        match (s.first(), k.first()) {
            (None, None) => true,
            (Some(&"**"), _) => go(&s[1..], k) || (k.first().is_some_and(|c| !c.starts_with('@')) && go(s, &k[1..])),
            (Some(&"*"), Some(c)) => !c.starts_with('@') && go(&s[1..], &k[1..]),
            (Some(a), Some(b)) => a == b && go(&s[1..], &k[1..]),
            _ => false,
        }
    }
    let s: Vec<&str> = selector.split('/').collect();
    let k: Vec<&str> = key.split('/').collect();
    go(&s, &k)
}

/// Zenoh's well-formedness rules for a key expression as our selectors write
/// it: non-empty chunks, wildcards only as whole chunks, canonical (`**` not
/// repeated, never `**/*`).
fn well_formed_selector(s: &str) -> bool {
    let chunks: Vec<&str> = s.split('/').collect();
    chunks.iter().all(|c| !c.is_empty() && (*c == "*" || *c == "**" || !c.contains(['*', '$', '?', '#'])))
        && chunks.windows(2).all(|w| !(w[0] == "**" && (w[1] == "**" || w[1] == "*")))
}

/// Concrete keys: no wildcards anywhere.
fn concrete(k: &str) -> bool {
    k.split('/').all(|c| !c.is_empty() && !c.contains(['*', '$', '?', '#']))
}

#[test]
fn every_topic_has_its_documented_key() {
    let r = robot("ur5-01");
    let want = [
        "temu/v1/ur5-01/sensor/tactile",
        "temu/v1/ur5-01/sensor/rgb",
        "temu/v1/ur5-01/sensor/side_cam",
        "temu/v1/ur5-01/sensor/top_cam",
        "temu/v1/ur5-01/sensor/ft",
        "temu/v1/ur5-01/sensor/gripper",
        "temu/v1/ur5-01/sensor/joints",
        "temu/v1/ur5-01/episode/events",
        "temu/v1/ur5-01/window",
        "temu/v1/ur5-01/prediction",
        "temu/v1/ur5-01/alert/slip",
        "temu/v1/ur5-01/window/spec",
        "temu/v1/ur5-01/window/onset",
        "temu/v1/ur5-01/window/onset/spec",
        "temu/v1/ur5-01/prediction/onset",
        "temu/v1/ur5-01/alert/slipping",
    ];
    let got: Vec<String> = Topic::ALL.iter().map(|&t| keys::key(&r, t)).collect();
    assert_eq!(got, want);
    for s in Stream::ALL {
        assert_eq!(keys::stream_key(&r, s), keys::key(&r, Topic::Stream(s)));
        assert_eq!(keys::key(&r, s.into()), keys::key(&r, Topic::Stream(s)));
    }
}

#[test]
fn every_topic_round_trips() {
    for id in ["r", "robot_7", "A-b_C-9", &"z".repeat(64)] {
        let r = robot(id);
        for t in Topic::ALL {
            let k = keys::key(&r, t);
            assert!(concrete(&k), "{k}");
            assert_eq!(keys::parse(&k), Ok((r.clone(), t)), "{k}");
        }
    }
}

#[test]
fn malformed_keys_are_rejected() {
    use KeyError::*;
    let name = |name: &str, problem| InvalidName { what: "robot id", name: name.into(), problem };
    let cases: Vec<(&str, KeyError)> = vec![
        ("", WrongRoot { found: "".into() }),
        ("temu", MissingChunk { position: 1, expected: "v1" }),
        ("tem/v1/r/window", WrongRoot { found: "tem".into() }),
        ("/temu/v1/r/window", WrongRoot { found: "".into() }),
        ("TEMU/v1/r/window", WrongRoot { found: "TEMU".into() }),
        ("temu/v2/r/window", WrongVersion { found: "v2".into() }),
        ("temu//r/window", WrongVersion { found: "".into() }),
        ("temu/v1", MissingChunk { position: 2, expected: "a robot id" }),
        ("temu/v1/", name("", NameProblem::Empty)),
        ("temu/v1//window", name("", NameProblem::Empty)),
        ("temu/v1/*/window", name("*", NameProblem::BadChar('*'))),
        ("temu/v1/**/window", name("**", NameProblem::BadChar('*'))),
        ("temu/v1/r$*/window", name("r$*", NameProblem::BadChar('$'))),
        ("temu/v1/r?/window", name("r?", NameProblem::BadChar('?'))),
        ("temu/v1/r#/window", name("r#", NameProblem::BadChar('#'))),
        ("temu/v1/@service/a/b", name("@service", NameProblem::BadChar('@'))),
        ("temu/v1/robøt/window", name("robøt", NameProblem::BadChar('ø'))),
        ("temu/v1/a.b/window", name("a.b", NameProblem::BadChar('.'))),
        ("temu/v1/r", MissingChunk { position: 3, expected: "sensor, episode, window, prediction or alert" }),
        (
            "temu/v1/r/",
            UnexpectedChunk { position: 3, found: "".into(), expected: "sensor, episode, window, prediction or alert" },
        ),
        // A robot id "a/b" is two chunks: "b" is not a topic.
        (
            "temu/v1/a/b/window",
            UnexpectedChunk {
                position: 3,
                found: "b".into(),
                expected: "sensor, episode, window, prediction or alert",
            },
        ),
        (
            "temu/v1/r/*",
            UnexpectedChunk {
                position: 3,
                found: "*".into(),
                expected: "sensor, episode, window, prediction or alert",
            },
        ),
        (
            "temu/v1/r/**",
            UnexpectedChunk {
                position: 3,
                found: "**".into(),
                expected: "sensor, episode, window, prediction or alert",
            },
        ),
        ("temu/v1/r/sensor", MissingChunk { position: 4, expected: "a sensor stream name" }),
        ("temu/v1/r/sensor/events", UnknownStream { found: "events".into() }),
        ("temu/v1/r/sensor/lidar", UnknownStream { found: "lidar".into() }),
        ("temu/v1/r/sensor/*", UnknownStream { found: "*".into() }),
        ("temu/v1/r/sensor/FT", UnknownStream { found: "FT".into() }),
        ("temu/v1/r/episode", MissingChunk { position: 4, expected: "events" }),
        ("temu/v1/r/episode/start", UnexpectedChunk { position: 4, found: "start".into(), expected: "events" }),
        ("temu/v1/r/alert/drop", UnexpectedChunk { position: 4, found: "drop".into(), expected: "slip or slipping" }),
        ("temu/v1/r/window/extra", UnexpectedChunk { position: 4, found: "extra".into(), expected: "spec, onset or nothing" }),
        ("temu/v1/r/window/spec/x", TrailingChunks { position: 5, extra: "x".into() }),
        ("temu/v1/r/window/", UnexpectedChunk { position: 4, found: "".into(), expected: "spec, onset or nothing" }),
        ("temu/v1/r/window/onset/x", UnexpectedChunk { position: 5, found: "x".into(), expected: "spec or nothing" }),
        ("temu/v1/r/window/onset/spec/x", TrailingChunks { position: 6, extra: "x".into() }),
        ("temu/v1/r/prediction/a/b", UnexpectedChunk { position: 4, found: "a".into(), expected: "onset or nothing" }),
        ("temu/v1/r/prediction/onset/b", TrailingChunks { position: 5, extra: "b".into() }),
        ("temu/v1/r/alert/slipping/1", TrailingChunks { position: 5, extra: "1".into() }),
        ("temu/v1/r/sensor/ft/x", TrailingChunks { position: 5, extra: "x".into() }),
        ("temu/v1/r/episode/events/**", TrailingChunks { position: 5, extra: "**".into() }),
        ("temu/v1/r/alert/slip/1", TrailingChunks { position: 5, extra: "1".into() }),
    ];
    for (k, want) in cases {
        assert_eq!(keys::parse(k), Err(want), "{k:?}");
    }
    let long = "x".repeat(65);
    assert_eq!(
        keys::parse(&format!("temu/v1/{long}/window")),
        Err(name(&long, NameProblem::TooLong { len: 65, max: 64 }))
    );
}

#[test]
fn robot_ids_are_validated() {
    for ok in ["a", "Z", "0", "-", "_", "ur5e-left_01", &"a".repeat(64)] {
        let r: RobotId = ok.parse().unwrap();
        assert_eq!(r.as_str(), ok);
        assert_eq!(r.to_string(), ok);
        assert_eq!(RobotId::try_from(ok).unwrap(), r);
        assert_eq!(RobotId::try_from(ok.to_string()).unwrap(), r);
        assert_eq!(String::from(r.clone()), ok);
        assert_eq!(r.into_string(), ok);
    }
    let bad = |s: &str| RobotId::new(s).unwrap_err();
    assert!(matches!(bad(""), KeyError::InvalidName { problem: NameProblem::Empty, .. }));
    assert!(matches!(
        bad(&"a".repeat(65)),
        KeyError::InvalidName { problem: NameProblem::TooLong { len: 65, max: 64 }, .. }
    ));
    for (s, c) in
        [("a/b", '/'), ("a b", ' '), ("a*", '*'), ("$*", '$'), ("@r", '@'), ("a.b", '.'), ("é", 'é'), ("a\n", '\n')]
    {
        assert_eq!(
            bad(s),
            KeyError::InvalidName { what: "robot id", name: s.into(), problem: NameProblem::BadChar(c) }
        );
    }
    // Multi-byte characters count in bytes (a key is bytes on the wire).
    assert!(bad(&"é".repeat(40)).to_string().contains("robot id"));
}

#[test]
fn robot_ids_serialize_as_validated_strings() {
    let r = robot("arm-3");
    assert_eq!(serde_json::to_string(&r).unwrap(), "\"arm-3\"");
    assert_eq!(serde_json::from_str::<RobotId>("\"arm-3\"").unwrap(), r);
    for bad in ["\"\"", "\"a/b\"", "\"*\"", "3"] {
        assert!(serde_json::from_str::<RobotId>(bad).is_err(), "{bad}");
    }
    let err = serde_json::from_str::<RobotId>("\"a/b\"").unwrap_err().to_string();
    assert!(err.contains("robot id"), "{err}");
}

#[test]
fn liveliness_keys_round_trip_and_are_validated() {
    let k = keys::liveliness_key("archive", "host-1.lab_2").unwrap();
    assert_eq!(k, "temu/v1/@service/archive/host-1.lab_2");
    assert_eq!(keys::parse_liveliness(&k), Ok(("archive".into(), "host-1.lab_2".into())));

    assert!(matches!(
        keys::liveliness_key("", "i"),
        Err(KeyError::InvalidName { what: "service name", problem: NameProblem::Empty, .. })
    ));
    assert!(matches!(
        keys::liveliness_key("s", "a/b"),
        Err(KeyError::InvalidName { what: "instance name", problem: NameProblem::BadChar('/'), .. })
    ));
    for bad in ["*", "**", "$*x", "a?", "#", "@x"] {
        assert!(keys::liveliness_key(bad, "i").is_err(), "{bad}");
        assert!(keys::liveliness_key("s", bad).is_err(), "{bad}");
    }
    use KeyError::*;
    let cases = [
        ("temu/v1/robot/window", UnexpectedChunk { position: 2, found: "robot".into(), expected: "@service" }),
        ("temu/v1", MissingChunk { position: 2, expected: "@service" }),
        ("temu/v1/@service", MissingChunk { position: 3, expected: "a service name" }),
        ("temu/v1/@service/s", MissingChunk { position: 4, expected: "an instance name" }),
        ("temu/v1/@service/s/i/x", TrailingChunks { position: 5, extra: "x".into() }),
        ("temu/v2/@service/s/i", WrongVersion { found: "v2".into() }),
    ];
    for (k, want) in cases {
        assert_eq!(keys::parse_liveliness(k), Err(want), "{k}");
    }
    assert!(matches!(keys::parse_liveliness("temu/v1/@service/*/i"), Err(InvalidName { what: "service name", .. })));
    // Each parser refuses the other's keys.
    assert!(keys::parse(&k).is_err());
    assert!(keys::parse_liveliness(&keys::key(&robot("r"), Topic::Window)).is_err());
}

/// Every key a small fleet produces, robot keys and liveliness tokens.
fn universe() -> Vec<String> {
    let mut all: Vec<String> =
        ["r1", "r2", "sensor", "episode"].iter().flat_map(|r| Topic::ALL.map(|t| keys::key(&robot(r), t))).collect();
    all.push(keys::liveliness_key("temu", "a").unwrap());
    all.push(keys::liveliness_key("archive", "b").unwrap());
    all
}

fn selected(selectors: &[String]) -> Vec<String> {
    universe().into_iter().filter(|k| selectors.iter().any(|s| matches(s, k))).collect()
}

fn robot_keys(robots: &[&str], topics: &[Topic]) -> Vec<String> {
    let mut v: Vec<String> = robots.iter().flat_map(|r| topics.iter().map(|&t| keys::key(&robot(r), t))).collect();
    let order = universe();
    v.sort_by_key(|k| order.iter().position(|u| u == k));
    v
}

#[test]
fn all_streams_selects_exactly_the_stream_keys() {
    let streams: Vec<Topic> = Stream::ALL.map(Topic::Stream).to_vec();
    let sel = keys::all_streams(None);
    assert_eq!(sel, ["temu/v1/*/sensor/*", "temu/v1/*/episode/events"]);
    assert!(sel.iter().all(|s| well_formed_selector(s)));
    assert_eq!(selected(&sel), robot_keys(&["r1", "r2", "sensor", "episode"], &streams));

    let sel = keys::all_streams(Some(&robot("r2")));
    assert_eq!(sel, ["temu/v1/r2/sensor/*", "temu/v1/r2/episode/events"]);
    assert_eq!(selected(&sel), robot_keys(&["r2"], &streams));
}

#[test]
fn topic_selectors_select_exactly_their_topic() {
    for t in Topic::ALL {
        let all = keys::topic_selector(None, t);
        assert!(well_formed_selector(&all), "{all}");
        assert_eq!(selected(&[all]), robot_keys(&["r1", "r2", "sensor", "episode"], &[t]));
        let one = keys::topic_selector(Some(&robot("r1")), t);
        assert_eq!(one, keys::key(&robot("r1"), t));
        assert_eq!(selected(&[one]), robot_keys(&["r1"], &[t]));
    }
    assert_eq!(keys::topic_selector(None, Topic::Prediction), "temu/v1/*/prediction");
    // A consumer of today's predictive keys sees none of the onset model's.
    assert_eq!(selected(&[keys::topic_selector(None, Topic::SlipAlert)]), robot_keys(&["r1", "r2", "sensor", "episode"], &[Topic::SlipAlert]));
}

#[test]
fn each_task_has_its_own_keys() {
    use temu_schemas::keys::Task;
    let r = robot("r1");
    let k = |t: Topic| keys::key(&r, t);
    assert_eq!(k(Task::Predictive.window_topic()), "temu/v1/r1/window");
    assert_eq!(k(Task::Predictive.alert_topic()), "temu/v1/r1/alert/slip");
    assert_eq!(k(Task::Onset.window_topic()), "temu/v1/r1/window/onset");
    assert_eq!(k(Task::Onset.spec_topic()), "temu/v1/r1/window/onset/spec");
    assert_eq!(k(Task::Onset.prediction_topic()), "temu/v1/r1/prediction/onset");
    assert_eq!(k(Task::Onset.alert_topic()), "temu/v1/r1/alert/slipping");
    for t in Task::ALL {
        assert_eq!(Task::from_name(t.name()), Some(t));
    }
    assert!(keys::parse("temu/v1/r1/window/onset/other").is_err());
    assert!(keys::parse("temu/v1/r1/alert/sliding").is_err());
    assert!(keys::parse("temu/v1/r1/prediction/x").is_err());
}

#[test]
fn fleet_and_robot_selectors_skip_liveliness_tokens() {
    assert_eq!(keys::fleet(), "temu/v1/**");
    assert_eq!(selected(&[keys::fleet()]), robot_keys(&["r1", "r2", "sensor", "episode"], &Topic::ALL));
    let r = keys::robot_selector(&robot("sensor"));
    assert_eq!(r, "temu/v1/sensor/**");
    assert_eq!(selected(&[r]), robot_keys(&["sensor"], &Topic::ALL));
}

#[test]
fn liveliness_selectors_select_only_tokens() {
    let all = keys::liveliness_selector(None).unwrap();
    assert_eq!(all, "temu/v1/@service/**");
    assert_eq!(
        selected(&[all]),
        [keys::liveliness_key("temu", "a").unwrap(), keys::liveliness_key("archive", "b").unwrap()]
    );
    let one = keys::liveliness_selector(Some("archive")).unwrap();
    assert_eq!(one, "temu/v1/@service/archive/*");
    assert_eq!(selected(&[one]), [keys::liveliness_key("archive", "b").unwrap()]);
    assert!(keys::liveliness_selector(Some("*")).is_err());
}

#[test]
fn errors_say_what_is_wrong() {
    let e = keys::parse("temu/v2/r/window").unwrap_err().to_string();
    assert!(e.contains("v2") && e.contains("v1"), "{e}");
    let e = keys::parse("temu/v1/a b/window").unwrap_err().to_string();
    assert!(e.contains("robot id") && e.contains("' '"), "{e}");
}

proptest! {
    #[test]
    fn prop_valid_robot_ids_round_trip(id in "[A-Za-z0-9_-]{1,64}", t in prop::sample::select(Topic::ALL.to_vec())) {
        let r = RobotId::new(id.clone()).unwrap();
        prop_assert_eq!(r.as_str(), id.as_str());
        let k = keys::key(&r, t);
        prop_assert!(concrete(&k));
        prop_assert_eq!(keys::parse(&k), Ok((r.clone(), t)));
        let back: RobotId = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        prop_assert_eq!(back, r);
    }

    /// `RobotId::new` accepts exactly the documented charset and length.
    #[test]
    fn prop_robot_id_rule(id in prop_oneof!["\\PC{0,70}", "[A-Za-z0-9_./*$@?#-]{0,70}"]) {
        let want = (1..=64).contains(&id.len())
            && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        prop_assert_eq!(RobotId::new(id.clone()).is_ok(), want, "{:?}", id);
    }

    /// Random keys never panic the parsers, and whatever parses rebuilds to itself.
    #[test]
    fn prop_parse_is_exact(k in prop_oneof![
        "[a-z0-9/@*._-]{0,40}",
        "temu/v1/[a-z*@]{0,4}(/[a-z_*]{0,8}){0,3}",
    ]) {
        if let Ok((r, t)) = keys::parse(&k) {
            prop_assert_eq!(keys::key(&r, t), k.clone());
        }
        if let Ok((s, i)) = keys::parse_liveliness(&k) {
            prop_assert_eq!(keys::liveliness_key(&s, &i).unwrap(), k);
        }
    }
}

#[test]
fn control_keys() {
    use temu_schemas::keys::{control_key, control_selector};
    assert_eq!(control_key("infer", "host-1", "reload").unwrap(), "temu/v1/@control/infer/host-1/reload");
    assert_eq!(control_selector("infer", "reload").unwrap(), "temu/v1/@control/infer/*/reload");
    assert!(control_key("infer", "a/b", "reload").is_err());
    assert!(control_key("infer", "x", "").is_err());
    // Control keys never collide with a robot's keys or the liveliness tokens.
    assert!(temu_schemas::keys::parse("temu/v1/@control/infer/x/reload").is_err());
}

#[test]
fn topic_selectors_per_robot_or_all() {
    assert_eq!(keys::topic_selectors(&[], Topic::SlipAlert), vec!["temu/v1/*/alert/slip".to_string()]);
    assert_eq!(
        keys::topic_selectors(&[robot("r1"), robot("r2")], Topic::Window),
        vec!["temu/v1/r1/window".to_string(), "temu/v1/r2/window".to_string()]
    );
}

#[test]
fn robot_chunk_is_the_parsed_robot_of_every_valid_key() {
    for key in ["temu/v1/r7/sensor/ft", "temu/v1/arm-2/episode/events", "temu/v1/r0/window", "temu/v1/r0/window/spec"] {
        let (robot, _) = keys::parse(key).unwrap();
        assert_eq!(keys::robot_chunk(key), Some(robot.as_str()), "{key}");
    }
    assert_eq!(keys::robot_chunk("temu/v1/r1"), Some("r1"));
    assert_eq!(keys::robot_chunk("temu/v2/r1/sensor/ft"), None);
    assert_eq!(keys::robot_chunk("other/v1/r1/sensor/ft"), None);
    assert_eq!(keys::robot_chunk("temu/v1"), None);
    assert_eq!(keys::robot_chunk("temuv1/r1"), None);
}
