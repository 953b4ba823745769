//! The msgpack codec against frames captured from the real openpi-client encoder
//! (tests/fixtures/serve/capture.py, openpi-client 0.1.2 with numpy 1.26).

use robust_wam::serve::codec::{decode_observation, encode};
use robust_wam::serve::{DType, Item, NdArray};

fn fixture(name: &str) -> Vec<u8> {
    let path = format!("{}/tests/fixtures/serve/{name}", env!("CARGO_MANIFEST_DIR"));
    std::fs::read(&path).unwrap_or_else(|e| panic!("reading {path}: {e}"))
}

#[test]
fn decodes_a_libero_observation_from_the_real_client() {
    let obs = decode_observation(&fixture("libero_obs.msgpack")).unwrap();
    assert_eq!(
        obs.keys().collect::<Vec<_>>(),
        [
            "observation/image",
            "observation/state",
            "observation/wrist_image",
            "prompt"
        ]
    );
    let image = obs["observation/image"].as_array().unwrap();
    assert_eq!(image.dtype(), DType::U8);
    assert_eq!(image.shape(), &[4, 4, 3]);
    let want: Vec<u8> = (0..48u32).map(|i| (i * 5 % 256) as u8).collect();
    assert_eq!(image.data(), &want[..]);
    let wrist = obs["observation/wrist_image"].as_array().unwrap();
    assert_eq!(wrist.data()[0], 255);
    let state = obs["observation/state"].as_array().unwrap();
    assert_eq!(state.dtype(), DType::F64);
    assert_eq!(state.shape(), &[8]);
    assert_eq!(
        state.to_f64_vec(),
        vec![0.1, -0.2, 0.3, 1.5, -1.25, 0.0, 0.04, -0.04]
    );
    assert_eq!(obs["prompt"].as_str(), Some("put the bowl on the plate"));
}

#[test]
fn decodes_every_dtype_from_the_real_client() {
    let obs = decode_observation(&fixture("dtypes.msgpack")).unwrap();
    for d in DType::ALL {
        let a = obs[d.numpy_str()]
            .as_array()
            .unwrap_or_else(|| panic!("{d} is not an array"));
        assert_eq!(a.dtype(), d);
        assert_eq!(a.shape(), &[2, 3], "{d}");
        let want: Vec<f64> = if d == DType::Bool {
            vec![0., 1., 0., 1., 0., 1.]
        } else {
            (0..6).map(f64::from).collect()
        };
        assert_eq!(a.to_f64_vec(), want, "{d}");
    }
    let neg = obs["neg_i8"].as_array().unwrap();
    assert_eq!(neg.to_f64_vec(), vec![-128., 127.]);
    match &obs["scalar_f32"] {
        Item::Scalar { dtype, value } => {
            assert_eq!(dtype, "<f4");
            assert_eq!(value.as_f64(), Some(2.5));
        }
        other => panic!("scalar decoded as {other:?}"),
    }
    let zero_d = obs["zero_d"].as_array().unwrap();
    assert_eq!(zero_d.shape(), &[] as &[usize]);
    assert_eq!(zero_d.to_f64_vec(), vec![7.0]);
    match &obs["nested"] {
        Item::Map(m) => assert_eq!(m["cam_high"].as_array().unwrap().shape(), &[3, 2, 2]),
        other => panic!("nested decoded as {other:?}"),
    }
    match &obs["list"] {
        Item::List(l) => assert_eq!(l[1].as_str(), Some("two")),
        other => panic!("list decoded as {other:?}"),
    }
}

#[test]
fn encodes_actions_exactly_as_the_real_client_does() {
    let a = NdArray::from_f32(vec![2, 3], &[0., 1., 2., 3., 4., 5.]).unwrap();
    let frame = encode(&rmpv::Value::Map(vec![(
        rmpv::Value::from("actions"),
        a.to_value(),
    )]));
    assert_eq!(frame, fixture("actions.msgpack"));
}
