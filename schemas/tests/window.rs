//! Window spec (JSON, JSON Schema, validation, id) and the window wire
//! encoding (layout, round trips, hostile input).

use std::collections::BTreeSet;

use proptest::prelude::*;
use serde_json::Value;
use temu_schemas::window::*;

// ---------------------------------------------------------------------------
// Spec

fn keys(v: &Value) -> BTreeSet<String> {
    v.as_object().map(|o| o.keys().cloned().collect()).unwrap_or_default()
}

fn schema() -> Value {
    serde_json::from_str(WINDOW_SPEC_JSON_SCHEMA).expect("the schema is JSON")
}

/// Follows a `$ref` to `#/$defs/...`, or `oneOf: [null, $ref]`.
fn resolve<'a>(schema: &'a Value, node: &'a Value) -> &'a Value {
    let node = match node.get("oneOf").and_then(Value::as_array) {
        Some(alts) => alts.iter().find(|a| a.get("$ref").is_some()).unwrap_or(node),
        None => node,
    };
    match node.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let name = r.strip_prefix("#/$defs/").expect("local refs only");
            &schema["$defs"][name]
        }
        None => node,
    }
}

/// Every object of `doc` has exactly the properties its schema node lists,
/// and the schema forbids others.
fn assert_matches_schema(schema: &Value, node: &Value, doc: &Value, path: &str) {
    let node = resolve(schema, node);
    if let Some(props) = node.get("properties") {
        // Every property written is in the schema; every required one is written (optional ones,
        // such as `reference.contact`, may be left out).
        let (written, listed) = (keys(doc), keys(props));
        assert!(written.is_subset(&listed), "property set of {path}: {written:?} not within {listed:?}");
        assert_eq!(node["additionalProperties"], Value::Bool(false), "{path} must forbid unknown properties");
        for req in node["required"].as_array().expect("required list") {
            assert!(props.get(req.as_str().unwrap()).is_some(), "{path}: required {req} is not a property");
            assert!(written.contains(req.as_str().unwrap()), "{path}: required {req} is not written");
        }
        for (k, v) in doc.as_object().unwrap() {
            if !v.is_null() {
                assert_matches_schema(schema, &props[k], v, &format!("{path}.{k}"));
            }
        }
    } else if let Some(item) = node.get("additionalProperties").filter(|a| a.is_object()) {
        for (k, v) in doc.as_object().expect("a map") {
            assert_matches_schema(schema, item, v, &format!("{path}.{k}"));
        }
    }
}

fn full_spec() -> WindowSpec {
    let mut s = WindowSpec::seeds_default();
    s.normalization =
        Some(Normalization { ft_mean: [0.0; 6], ft_std: [1.0; 6], proprio_mean: [0.5; 15], proprio_std: [2.0; 15] });
    s.clock_offsets_ns.insert("ft".into(), -5);
    s.skew_ns = 10_000_000;
    s.ends = temu_schemas::window::Ends::Frames { stream: temu_schemas::Stream::Tactile };
    s
}

#[test]
fn default_spec_json_has_exactly_the_schema_properties() {
    let schema = schema();
    assert_eq!(schema["$schema"], "https://json-schema.org/draft/2020-12/schema");
    let doc: Value = serde_json::from_str(&WindowSpec::seeds_default().to_json()).unwrap();
    // The default leaves out only `skew_ns` and `ends` (written when set, so old ids stand).
    let mut with_skew = keys(&doc);
    with_skew.insert("skew_ns".to_string());
    with_skew.insert("ends".to_string());
    assert_eq!(with_skew, keys(&schema["properties"]));
    assert_matches_schema(&schema, &schema, &doc, "spec");
    let doc: Value = serde_json::from_str(&full_spec().to_json()).unwrap();
    assert_eq!(keys(&doc), keys(&schema["properties"]));
    assert_matches_schema(&schema, &schema, &doc, "full spec");
    // Only the Option fields may be absent (serde reads them as None).
    let required: BTreeSet<String> =
        schema["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_string()).collect();
    let optional: BTreeSet<String> = keys(&doc).difference(&required).cloned().collect();
    assert_eq!(optional, ["ends", "ft", "normalization", "skew_ns"].map(String::from).into());
    // The schema's constants are this build's.
    assert_eq!(schema["properties"]["format"]["const"], WINDOW_SPEC_FORMAT);
    assert_eq!(schema["properties"]["version"]["const"], WINDOW_SPEC_VERSION);
}

#[test]
fn optional_fields_may_be_omitted() {
    let mut doc: Value = serde_json::from_str(&WindowSpec::seeds_default().to_json()).unwrap();
    let obj = doc.as_object_mut().unwrap();
    obj.remove("ft");
    obj.remove("normalization");
    let s = WindowSpec::from_json(&doc.to_string()).unwrap();
    assert_eq!(s.ft, None);
    assert_eq!(s.normalization, None);
}

#[test]
fn spec_json_round_trips_and_is_stable() {
    for s in [WindowSpec::seeds_default(), full_spec()] {
        let json = s.to_json();
        let back = WindowSpec::from_json(&json).unwrap();
        assert_eq!(back, s);
        assert_eq!(back.to_json(), json, "to_json is stable");
        assert_eq!(back.id(), s.id());
    }
    assert_ne!(WindowSpec::seeds_default().id(), full_spec().id());
    // Pinned: the id is part of the contract (consumers compare it). If this
    // changes, the canonical JSON changed and every stored id is stale.
    assert_eq!(WindowSpec::seeds_default().id(), "6c29e81f1b56d632");
}

/// `skew_ns` is written only when set, so every spec written before it
/// existed keeps its id; set, it is part of the id and round-trips.
#[test]
fn skew_is_left_out_of_the_json_unless_set() {
    let mut s = WindowSpec::seeds_default();
    assert!(!s.canonical_json().contains("skew_ns"));
    s.skew_ns = 20_000_000;
    let json = s.to_json();
    assert!(json.contains("\"skew_ns\": 20000000"), "{json}");
    let back = WindowSpec::from_json(&json).unwrap();
    assert_eq!(back.skew_ns, 20_000_000);
    assert_ne!(back.id(), WindowSpec::seeds_default().id());
    let old = WindowSpec::seeds_default().to_json();
    assert_eq!(WindowSpec::from_json(&old).unwrap().skew_ns, 0);
}

#[test]
fn canonical_json_of_the_default_is_pinned() {
    let want = r#"{"format":"temu-window-spec","version":1,"timestep_ns":1000000000,"timesteps":9,"hop_ns":250000000,"lateness_ns":200000000,"history_ns":30000000000,"images":{"rgb":{"frames":3,"width":32,"height":24},"tactile":{"frames":3,"width":32,"height":32}},"ft":{"readings":10},"proprio":true,"sampling":"nearest","reference":{"contact_force_n":1.0,"subtract":true},"clock_offsets_ns":{},"normalization":null}"#;
    assert_eq!(WindowSpec::seeds_default().canonical_json(), want);
    assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
    assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
}

fn field_of(e: SpecError) -> String {
    match e {
        SpecError::Invalid { field, .. } => field,
        other => panic!("expected a field error, got {other}"),
    }
}

#[test]
fn validation_names_the_field() {
    type Edit = fn(&mut WindowSpec);
    let cases: Vec<(&str, Edit)> = vec![
        ("format", |s| s.format = "x".into()),
        ("version", |s| s.version = 2),
        ("timestep_ns", |s| s.timestep_ns = 0),
        ("timestep_ns", |s| s.timestep_ns = -1),
        ("timesteps", |s| s.timesteps = 0),
        ("timesteps", |s| s.timesteps = 5000),
        ("timesteps", |s| {
            s.timestep_ns = MAX_DURATION_NS;
            s.timesteps = 2
        }),
        ("hop_ns", |s| s.hop_ns = 0),
        ("lateness_ns", |s| s.lateness_ns = -1),
        ("lateness_ns", |s| s.lateness_ns = s.span_ns()),
        ("skew_ns", |s| s.skew_ns = -1),
        ("skew_ns", |s| s.skew_ns = s.lateness_ns + 1),
        ("history_ns", |s| s.history_ns = s.span_ns() - 1),
        ("history_ns", |s| s.history_ns = MAX_DURATION_NS + 1),
        ("images.ft", |s| {
            s.images.insert("ft".into(), ImageInput { frames: 1, width: 1, height: 1 });
        }),
        ("images.cam9", |s| {
            s.images.insert("cam9".into(), ImageInput { frames: 1, width: 1, height: 1 });
        }),
        ("images.rgb.frames", |s| s.images.get_mut("rgb").unwrap().frames = 0),
        ("images.rgb.width", |s| s.images.get_mut("rgb").unwrap().width = 0),
        ("images.tactile.height", |s| s.images.get_mut("tactile").unwrap().height = 1025),
        ("images.tactile.frames", |s| {
            *s.images.get_mut("tactile").unwrap() = ImageInput { frames: 4096, width: 1024, height: 1024 }
        }),
        ("ft.readings", |s| s.ft = Some(FtInput { readings: 0 })),
        ("ft.readings", |s| {
            s.timesteps = 4096;
            s.timestep_ns = 1_000_000;
            s.lateness_ns = 0;
            s.ft = Some(FtInput { readings: 4096 })
        }),
        ("images", |s| {
            s.images.clear();
            s.ft = None;
            s.proprio = false
        }),
        ("reference.contact_force_n", |s| s.reference.contact_force_n = 0.0),
        ("reference.contact_force_n", |s| s.reference.contact_force_n = f32::NAN),
        ("clock_offsets_ns.events", |s| {
            s.clock_offsets_ns.insert("events".into(), 1);
        }),
        ("clock_offsets_ns.lidar", |s| {
            s.clock_offsets_ns.insert("lidar".into(), 1);
        }),
        ("normalization.ft_std[2]", |s| {
            let mut n = full_spec().normalization.unwrap();
            n.ft_std[2] = 0.0;
            s.normalization = Some(n)
        }),
        ("normalization.proprio_std[14]", |s| {
            let mut n = full_spec().normalization.unwrap();
            n.proprio_std[14] = f32::INFINITY;
            s.normalization = Some(n)
        }),
        ("normalization.proprio_mean[3]", |s| {
            let mut n = full_spec().normalization.unwrap();
            n.proprio_mean[3] = f32::NAN;
            s.normalization = Some(n)
        }),
    ];
    for (field, edit) in cases {
        let mut s = WindowSpec::seeds_default();
        edit(&mut s);
        let e = s.validate().expect_err(field);
        let msg = e.to_string();
        assert_eq!(field_of(e), field, "{msg}");
        assert!(msg.contains(field), "{msg}");
    }
}

#[test]
fn from_json_checks_format_and_version_first() {
    let mut doc: Value = serde_json::from_str(&WindowSpec::seeds_default().to_json()).unwrap();
    doc["version"] = Value::from(2);
    doc["a_field_of_version_2"] = Value::from(1);
    assert_eq!(field_of(WindowSpec::from_json(&doc.to_string()).unwrap_err()), "version");
    doc["format"] = Value::from("other");
    assert_eq!(field_of(WindowSpec::from_json(&doc.to_string()).unwrap_err()), "format");

    let mut doc: Value = serde_json::from_str(&WindowSpec::seeds_default().to_json()).unwrap();
    doc["hop"] = Value::from(1);
    match WindowSpec::from_json(&doc.to_string()) {
        Err(SpecError::Json(m)) => assert!(m.contains("hop"), "{m}"),
        other => panic!("unknown field accepted: {other:?}"),
    }
    let mut doc: Value = serde_json::from_str(&WindowSpec::seeds_default().to_json()).unwrap();
    doc["images"]["rgb"]["channels"] = Value::from(3);
    assert!(matches!(WindowSpec::from_json(&doc.to_string()), Err(SpecError::Json(m)) if m.contains("channels")));
    let mut doc: Value = serde_json::from_str(&WindowSpec::seeds_default().to_json()).unwrap();
    doc["timesteps"] = Value::from(0);
    assert_eq!(field_of(WindowSpec::from_json(&doc.to_string()).unwrap_err()), "timesteps");
    assert!(matches!(WindowSpec::from_json("[1]"), Err(SpecError::Json(_))));
    assert!(matches!(WindowSpec::from_json("{"), Err(SpecError::Json(_))));
    assert!(matches!(WindowSpec::from_json("{}"), Err(SpecError::Invalid { .. })));
}

// ---------------------------------------------------------------------------
// Window wire encoding

fn sample_window() -> Window {
    Window {
        end_ns: -2,
        spec_id: "ab".into(),
        inputs: vec![WindowInput {
            name: "ft".into(),
            shape: vec![2, 1],
            data: Tensor::F32(vec![1.0, f32::from_bits(0x7FC0_0001)]),
            mask: vec![1, 0],
            reference: None,
        }],
        reference_found: true,
        dropped_non_finite: 3,
    }
}

#[test]
fn layout_is_as_documented() {
    let mut want = b"TW".to_vec();
    want.extend_from_slice(&2u16.to_le_bytes());
    want.push(0);
    want.extend_from_slice(&(-2i64).to_le_bytes());
    want.push(1);
    want.extend_from_slice(&3u32.to_le_bytes());
    want.extend_from_slice(&[2, b'a', b'b', 1, 2, b'f', b't', 2]);
    want.extend_from_slice(&2u32.to_le_bytes());
    want.extend_from_slice(&1u32.to_le_bytes());
    want.push(0); // dtype f32
    want.extend_from_slice(&0x3F80_0000u32.to_le_bytes());
    want.extend_from_slice(&0x7FC0_0001u32.to_le_bytes());
    want.extend_from_slice(&[1, 0]);
    want.push(0); // no reference
    let w = sample_window();
    assert_eq!(encode_window(&w), want);
    assert_eq!(encoded_window_len(&w), want.len());
    let back = decode_window(&want).unwrap();
    assert_eq!(back.inputs[0].data.as_f32().unwrap()[1].to_bits(), 0x7FC0_0001);
    let mut into = vec![0u8; want.len()];
    encode_window_into(&w, &mut into).unwrap();
    assert_eq!(into, want);
    assert!(encode_window_into(&w, &mut vec![0u8; want.len() + 1]).is_err(), "a buffer of another length");
    // Version 1 (f32 only) is refused by name.
    let mut v1 = want.clone();
    v1[2] = 1;
    assert_eq!(decode_window(&v1), Err(WindowDecodeError::UnsupportedVersion(1)));
}

/// A u8 image input of 2 timesteps x 1 frame of 1x2 pixels, with a reference.
fn u8_image_window() -> Window {
    Window {
        end_ns: 5,
        spec_id: "cd".into(),
        inputs: vec![WindowInput {
            name: "tactile".into(),
            shape: vec![2, 3, 1, 2],
            data: Tensor::U8(vec![10, 20, 30, 40, 50, 60, 0, 0, 0, 0, 0, 0]),
            mask: vec![1, 0],
            reference: Some(vec![5, 25, 30, 0, 255, 1]),
        }],
        reference_found: true,
        dropped_non_finite: 0,
    }
}

#[test]
fn u8_layout_and_model_values_are_as_documented() {
    let w = u8_image_window();
    let bytes = encode_window(&w);
    let mut want = b"TW".to_vec();
    want.extend_from_slice(&2u16.to_le_bytes());
    want.push(0);
    want.extend_from_slice(&5i64.to_le_bytes());
    want.push(1);
    want.extend_from_slice(&0u32.to_le_bytes());
    want.extend_from_slice(&[2, b'c', b'd', 1, 7]);
    want.extend_from_slice(b"tactile");
    want.push(4);
    for d in [2u32, 3, 1, 2] {
        want.extend_from_slice(&d.to_le_bytes());
    }
    want.push(1); // dtype u8
    want.extend_from_slice(&[10, 20, 30, 40, 50, 60, 0, 0, 0, 0, 0, 0]);
    want.extend_from_slice(&[1, 0]);
    want.push(1);
    want.extend_from_slice(&[5, 25, 30, 0, 255, 1]);
    assert_eq!(bytes, want);
    assert_eq!(decode_window(&bytes).unwrap(), w);
    // Model values: p/255 - r/255 at the present timestep, zeros at the masked one.
    let v = w.inputs[0].values();
    let px = [10u8, 20, 30, 40, 50, 60];
    let r = [5u8, 25, 30, 0, 255, 1];
    for k in 0..6 {
        assert_eq!(v[k].to_bits(), (f32::from(px[k]) / 255.0 - f32::from(r[k]) / 255.0).to_bits());
    }
    assert!(v[6..].iter().all(|x| x.to_bits() == 0));
    // Without a reference: p/255.
    let mut plain = w.clone();
    plain.inputs[0].reference = None;
    assert_eq!(plain.inputs[0].values()[..6], px.map(|p| f32::from(p) / 255.0));
    // to_f32 carries the same values as f32, without the reference; 4x the pixel bytes.
    let f = w.to_f32();
    assert_eq!(f.inputs[0].data.as_f32().unwrap(), v.as_slice());
    assert_eq!(f.inputs[0].reference, None);
    assert_eq!(decode_window(&encode_window(&f)).unwrap().inputs[0].values(), v);
    assert_eq!(encoded_window_len(&f) - encoded_window_len(&w), 12 * 3 - 6);
}

#[test]
fn a_reference_needs_a_u8_image_of_frames_of_three() {
    type Edit = fn(&mut Window);
    let edits: Vec<Edit> = vec![
        |w| w.inputs[0].reference.as_mut().unwrap().push(0),
        |w| w.inputs[0].shape = vec![2, 2, 1, 3],
        |w| w.inputs[0].shape = vec![2, 6],
        |w| {
            let i = &mut w.inputs[0];
            i.data = Tensor::F32(i.values());
        },
    ];
    for edit in edits {
        let mut w = u8_image_window();
        edit(&mut w);
        assert!(matches!(validate_window(&w), Err(WindowDecodeError::BadReference { .. })), "{w:?}");
        assert_eq!(decode_window(&encode_window(&w)), Err(WindowDecodeError::NonZeroFlags(WINDOW_INVALID_FLAGS)));
    }
    // A reference flag on an input that cannot carry one is refused when decoding.
    let mut w = sample_window();
    w.inputs[0].reference = None;
    let mut b = encode_window(&w);
    let n = b.len();
    b[n - 1] = 1;
    b.extend_from_slice(&[0; 8]);
    assert!(matches!(decode_window(&b), Err(WindowDecodeError::BadReference { .. })));
}

#[test]
fn invalid_windows_do_not_decode() {
    type Edit = fn(&mut Window);
    let edits: Vec<Edit> = vec![
        |w| w.inputs[0].data = Tensor::F32(vec![1.0]),
        |w| w.inputs[0].mask.push(1),
        |w| w.inputs[0].mask[0] = 2,
        |w| w.inputs[0].shape.clear(),
        |w| w.inputs[0].shape = vec![1; 9],
        |w| w.spec_id = "x".repeat(65),
        |w| w.inputs[0].name = "n".repeat(33),
        |w| {
            let i = w.inputs[0].clone();
            w.inputs = vec![i; 17]
        },
    ];
    for edit in edits {
        let mut w = sample_window();
        edit(&mut w);
        assert!(validate_window(&w).is_err(), "{w:?}");
        let bytes = encode_window(&w);
        assert_eq!(decode_window(&bytes), Err(WindowDecodeError::NonZeroFlags(WINDOW_INVALID_FLAGS)));
    }
}

#[test]
fn declared_sizes_are_checked_before_allocating() {
    // A huge shape with no data behind it: refused by the limit or by the
    // remaining length, never allocated.
    for dims in [[u32::MAX, u32::MAX], [1 << 13, 1 << 13], [1000, 1000]] {
        let mut b = encode_window(&Window { inputs: vec![], ..sample_window() });
        let n = b.len();
        b[n - 1] = 1; // input count
        b.extend_from_slice(&[2, b'f', b't', 2]);
        for d in dims {
            b.extend_from_slice(&d.to_le_bytes());
        }
        b.push(0); // dtype f32
        match decode_window(&b) {
            Err(WindowDecodeError::TooLarge { .. }) | Err(WindowDecodeError::Truncated { field: "input.data", .. }) => {
            }
            other => panic!("{dims:?}: {other:?}"),
        }
    }
}

fn any_f32() -> impl Strategy<Value = f32> {
    any::<u32>().prop_map(f32::from_bits)
}

fn window_input() -> impl Strategy<Value = WindowInput> {
    (prop::sample::select(INPUT_ORDER.to_vec()), prop::collection::vec(0u32..4, 1..=4)).prop_flat_map(
        |(name, shape)| {
            let n: usize = shape.iter().map(|&d| d as usize).product();
            let t = shape[0] as usize;
            let image = shape.len() == 4 && shape[1] > 0 && shape[1] % 3 == 0 && shape[2] * shape[3] > 0;
            let frame = if image { 3 * (shape[2] * shape[3]) as usize } else { 0 };
            let data = prop_oneof![
                prop::collection::vec(any_f32(), n).prop_map(Tensor::F32),
                prop::collection::vec(any::<u8>(), n).prop_map(Tensor::U8),
            ];
            let reference = prop::option::of(prop::collection::vec(any::<u8>(), frame));
            (data, prop::collection::vec(0u8..=1, t), reference).prop_map(move |(data, mask, reference)| {
                // A reference only where one is valid: a u8 image.
                let reference = reference.filter(|_| image && matches!(data, Tensor::U8(_)));
                WindowInput { name: name.to_string(), shape: shape.clone(), data, mask, reference }
            })
        },
    )
}

fn window() -> impl Strategy<Value = Window> {
    (any::<i64>(), "[0-9a-f]{0,16}", prop::collection::vec(window_input(), 0..5), any::<bool>(), any::<u32>()).prop_map(
        |(end_ns, spec_id, inputs, reference_found, dropped_non_finite)| Window {
            end_ns,
            spec_id,
            inputs,
            reference_found,
            dropped_non_finite,
        },
    )
}

fn same(a: &Window, b: &Window) -> bool {
    a.end_ns == b.end_ns
        && a.spec_id == b.spec_id
        && a.reference_found == b.reference_found
        && a.dropped_non_finite == b.dropped_non_finite
        && a.inputs.len() == b.inputs.len()
        && a.inputs.iter().zip(&b.inputs).all(|(x, y)| {
            x.name == y.name
                && x.shape == y.shape
                && x.mask == y.mask
                && x.reference == y.reference
                && match (&x.data, &y.data) {
                    (Tensor::F32(a), Tensor::F32(b)) => a.iter().map(|v| v.to_bits()).eq(b.iter().map(|v| v.to_bits())),
                    (Tensor::U8(a), Tensor::U8(b)) => a == b,
                    _ => false,
                }
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn windows_round_trip(w in window()) {
        prop_assert_eq!(validate_window(&w), Ok(()));
        let bytes = encode_window(&w);
        prop_assert_eq!(bytes.len(), encoded_window_len(&w));
        let back = decode_window(&bytes).unwrap();
        prop_assert!(same(&w, &back));
    }

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..256)) {
        let _ = decode_window(&bytes);
        let mut framed = b"TW\x02\x00\x00".to_vec();
        framed.extend_from_slice(&bytes);
        if let Ok(w) = decode_window(&framed) {
            prop_assert_eq!(encode_window(&w), framed);
        }
    }

    #[test]
    fn truncations_are_errors(w in window()) {
        let bytes = encode_window(&w);
        for n in 0..bytes.len() {
            prop_assert!(decode_window(&bytes[..n]).is_err(), "a {}-byte prefix decoded", n);
        }
        let mut longer = bytes.clone();
        longer.push(0);
        prop_assert_eq!(decode_window(&longer), Err(WindowDecodeError::TrailingBytes(1)));
    }

    #[test]
    fn mutations_decode_canonically_or_fail(w in window(), at in any::<prop::sample::Index>(), byte in any::<u8>()) {
        let mut bytes = encode_window(&w);
        let i = at.index(bytes.len());
        bytes[i] = byte;
        if let Ok(back) = decode_window(&bytes) {
            prop_assert_eq!(encode_window(&back), bytes);
        }
    }
}
