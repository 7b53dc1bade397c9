//! The schema says what real services carry: each service is made the way the services make it
//! (through `Bus`), then opened again with plain iceoryx2, and its static config (type names,
//! sizes, alignments, quality of service) compared with the schema's entry.

use iceoryx2::prelude::*;
use iceoryx2::service::static_config::message_type_details::{TypeDetail, TypeVariant};
use iceoryx2::service::static_config::publish_subscribe::StaticConfig as PublishSubscribeConfig;
use ipc_schema::bus::{Bus, ConstellationId, Svc};
use ipc_schema::messages::*;
use ipc_schema::schema::{schema, Pattern, ServiceSchema};
use serde_json::Value;

/// Opens publish-subscribe service `full` with payload `$p` and user header `$h` on `node`, and
/// checks its static config against `svc`.
macro_rules! check_publish_subscribe {
    ($node:expr, $full:expr, $svc:expr, $p:ty, $h:ty) => {{
        let name = ServiceName::new($full).unwrap();
        let service = $node.service_builder(&name).publish_subscribe::<$p>().user_header::<$h>().open().unwrap();
        check_publish_subscribe(service.static_config(), $svc);
    }};
}

fn detail(d: &TypeDetail) -> (String, usize, usize, bool) {
    (d.type_name().to_string(), d.size(), d.alignment(), d.variant() == TypeVariant::Dynamic)
}

fn size_of_named(name: &str) -> (usize, usize) {
    let s = schema();
    match s.messages.iter().find(|m| m.type_name == name) {
        Some(m) => (m.size, m.alignment),
        None => match name {
            "u8" => (1, 1),
            "u32" => (4, 4),
            other => panic!("{other} is not in the schema"),
        },
    }
}

fn check_qos(svc: &ServiceSchema, key: &str, real: impl Into<Value>) {
    assert_eq!(svc.qos.get(key), Some(&real.into()), "{}: {key}", svc.name);
}

fn check_publish_subscribe(config: &PublishSubscribeConfig, svc: &ServiceSchema) {
    let full = &svc.name;
    let payload = svc.payload.as_ref().unwrap();
    let details = config.message_type_details();
    let (size, align) = size_of_named(payload.type_name);
    assert_eq!(
        detail(&details.payload),
        (payload.type_name.to_string(), size, align, payload.variant == "dynamic"),
        "{full}"
    );
    match payload.user_header {
        Some(h) => {
            let (size, align) = size_of_named(h);
            assert_eq!(detail(&details.user_header), (h.to_string(), size, align, false), "{full}");
        }
        None => assert_eq!(details.user_header.type_name().to_string(), "()", "{full}"),
    }
    check_qos(svc, "max_publishers", config.max_publishers());
    check_qos(svc, "max_subscribers", config.max_subscribers());
    check_qos(svc, "max_nodes", config.max_nodes());
    check_qos(svc, "subscriber_max_buffer_size", config.subscriber_max_buffer_size());
    check_qos(svc, "history_size", config.history_size());
    check_qos(svc, "subscriber_max_borrowed_samples", config.subscriber_max_borrowed_samples());
    check_qos(svc, "safe_overflow", config.has_safe_overflow());
}

fn check_request_response<Req: ZeroCopySend + core::fmt::Debug, Resp: ZeroCopySend + core::fmt::Debug>(
    node: &Node<Svc>,
    full: &str,
    svc: &ServiceSchema,
) {
    let name = ServiceName::new(full).unwrap();
    let service = node.service_builder(&name).request_response::<Req, Resp>().open().unwrap();
    let config = service.static_config();
    let named = |n: &str| {
        let (size, align) = size_of_named(n);
        (n.to_string(), size, align, false)
    };
    assert_eq!(detail(&config.request_message_type_details().payload), named(svc.request.unwrap()));
    assert_eq!(detail(&config.response_message_type_details().payload), named(svc.response.unwrap()));
    check_qos(svc, "max_clients", config.max_clients());
    check_qos(svc, "max_servers", config.max_servers());
    check_qos(svc, "max_nodes", config.max_nodes());
    check_qos(svc, "max_active_requests_per_client", config.max_active_requests_per_client());
    check_qos(svc, "max_response_buffer_size", config.max_response_buffer_size());
    check_qos(svc, "max_loaned_requests", config.max_loaned_requests());
    check_qos(svc, "max_borrowed_responses_per_pending_response", config.max_borrowed_responses_per_pending_response());
    check_qos(svc, "safe_overflow_for_requests", config.has_safe_overflow_for_requests());
    check_qos(svc, "safe_overflow_for_responses", config.has_safe_overflow_for_responses());
}

fn check_event(node: &Node<Svc>, full: &str, qos_of: &ServiceSchema) {
    let name = ServiceName::new(full).unwrap();
    let service = node.service_builder(&name).event().open().unwrap();
    let config = service.static_config();
    check_qos(qos_of, "max_nodes", config.max_nodes());
    check_qos(qos_of, "max_listeners", config.max_listeners());
    check_qos(qos_of, "max_notifiers", config.max_notifiers());
    check_qos(qos_of, "event_id_max_value", config.event_id_max_value());
}

#[test]
fn every_service_carries_what_the_schema_says() {
    let id = ConstellationId::new(&format!("tschema-{}", std::process::id() % 1_000_000)).unwrap();
    {
        let bus = Bus::open(&id, "schema").unwrap();
        let plain = NodeBuilder::new().config(&id.config()).create::<Svc>().unwrap();
        let s = schema();
        let event_qos = s.services.iter().find(|x| x.pattern == Pattern::Event).unwrap().clone();
        assert_eq!(s.config.prefix, "iox2_cb_{id}_");
        for svc in &s.services {
            let topic = svc.name.strip_prefix("cotbus/{id}/").unwrap();
            let full = id.service_name(topic);
            // Made as the services make them; the ports stay alive while the service is opened.
            match (svc.pattern, topic) {
                (Pattern::PublishSubscribe, "observation" | "frame") => {
                    let _port = bus.outbox::<Observation>(topic).unwrap();
                    check_publish_subscribe!(plain, &full, svc, Observation, ());
                }
                (Pattern::PublishSubscribe, "action") => {
                    let _port = bus.outbox::<ActionChunk>(topic).unwrap();
                    check_publish_subscribe!(plain, &full, svc, ActionChunk, ());
                }
                (Pattern::PublishSubscribe, "image") => {
                    let _port = bus.slice_outbox::<u8, ImageHeader>(topic, MAX_IMAGE_BYTES).unwrap();
                    check_publish_subscribe!(plain, &full, svc, [u8], ImageHeader);
                }
                (Pattern::PublishSubscribe, _) => {
                    let _port = bus.token_outbox(topic, svc.payload.as_ref().unwrap().max_slice_len.unwrap()).unwrap();
                    check_publish_subscribe!(plain, &full, svc, [u32], TokenHeader);
                }
                (Pattern::RequestResponse, "episode") => {
                    let _port = bus.server::<EpisodeRequest, EpisodeResponse>(topic).unwrap();
                    check_request_response::<EpisodeRequest, EpisodeResponse>(&plain, &full, svc);
                }
                (Pattern::RequestResponse, _) => {
                    let _port = bus.server::<ControlRequest, ControlResponse>(topic).unwrap();
                    check_request_response::<ControlRequest, ControlResponse>(&plain, &full, svc);
                }
                (Pattern::Event, _) => {
                    let _port = bus.listener(topic).unwrap();
                    check_event(&plain, &full, svc);
                }
            }
            // The paired event of a data service has the events' quality of service.
            if svc.paired_event.is_some() {
                let _port = bus.listener(topic).unwrap();
                check_event(&plain, &full, &event_qos);
            }
        }
    }
    id.remove_leftovers();
    assert!(id.shm_files().is_empty());
}
