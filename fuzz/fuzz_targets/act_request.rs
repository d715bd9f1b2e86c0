//! Request validation: any bytes, decoded as an `ActRequest`, either fail
//! with INVALID_ARGUMENT naming a field, or give a tick that holds every
//! promise validation makes (finite, bounded, counts within the limits,
//! unique escort ids), and whose encoding back to protobuf validates again
//! to the same tick; and the request's tasking, likewise refused naming a
//! field under `tasking.`, or valid for that tick and the same once encoded
//! again.
#![no_main]

use libfuzzer_sys::fuzz_target;
use prost::Message;
use proto::policy::v1 as pb;
use domain::tactics::Tasking;
use wire::convert::{
    request_from_tick, tasking_request, tasking_to_proto, tick_from_request, MAX_HEADING,
    MAX_MAGNITUDE,
};
use wire::Limits;

fuzz_target!(|data: &[u8]| {
    let Ok(req) = pb::ActRequest::decode(data) else {
        return;
    };
    let cfg = Limits::default();
    let tick = match tick_from_request(&req, &cfg) {
        Ok(t) => t,
        Err(e) => {
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(!e.to_string().is_empty());
            return;
        }
    };
    let ok = |v: f32| v.is_finite() && v.abs() <= MAX_MAGNITUDE;
    let okv = |v: domain::Vec2| ok(v.x) && ok(v.y);
    assert!(!tick.escorts.is_empty() && tick.escorts.len() <= cfg.max_escorts);
    assert!(tick.attackers.len() <= cfg.max_tracks);
    assert!(tick.sim_time.is_finite() && tick.sim_time >= 0.0);
    assert!(okv(tick.hvu.position) && tick.hvu.heading.abs() <= MAX_HEADING);
    assert!(ok(tick.hvu.speed) && tick.hvu.speed >= 0.0 && ok(tick.hvu.damage));
    let mut ids: Vec<u32> = tick.escorts.iter().map(|e| e.escort_id).collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), tick.escorts.len());
    for e in &tick.escorts {
        assert!(okv(e.nav.position) && e.nav.heading.abs() <= MAX_HEADING && ok(e.nav.speed));
        assert!(e.radar_tracks.len() <= cfg.max_tracks);
        assert!(e.optical_detections.len() <= cfg.max_tracks);
        assert!(e
            .radar_tracks
            .iter()
            .all(|r| okv(r.position) && okv(r.velocity)));
        assert!(e
            .friendlies
            .iter()
            .all(|f| okv(f.position) && okv(f.velocity)));
    }
    for a in &tick.attackers {
        assert!(okv(a.position) && okv(a.velocity));
    }
    // Round trip: what validation accepted, encoded again, is accepted as the same tick.
    let again = tick_from_request(&request_from_tick(&tick), &cfg).expect("re-validates");
    assert_eq!(again, tick);
    // The fleet's tasking beside it: refused naming a field, or within
    // the limits, naming only the tick's escorts, each once, and the same
    // once encoded again.
    match tasking_request(&req, &tick, &cfg) {
        Err(e) => {
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(e.field.starts_with("tasking."), "{e}");
        }
        Ok(t) => {
            match &t {
                Tasking::Doctrine => {}
                Tasking::Ranks { engage, seconds } => {
                    assert!(*engage <= cfg.max_tracks);
                    assert!(seconds.iter().all(|&r| r < cfg.max_tracks));
                    assert!(seconds.len() <= cfg.max_escorts);
                }
                Tasking::Held(tasks) => {
                    assert!(tasks.len() <= tick.escorts.len());
                    for (i, k) in tasks.iter().enumerate() {
                        assert!(tick.escorts.iter().any(|e| e.escort_id == k.escort_id));
                        assert!(tasks[..i].iter().all(|o| o.escort_id != k.escort_id));
                    }
                }
            }
            let mut back = req.clone();
            back.tasking = tasking_to_proto(&t);
            assert_eq!(tasking_request(&back, &tick, &cfg).expect("re-validates"), t);
        }
    }
});
