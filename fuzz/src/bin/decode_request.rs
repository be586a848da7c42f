//! The request decoder: any bytes decode to a request or an error, and a
//! decoded request's embeddings and config convert or fail cleanly.

use litee::service::protocol::{decode, Header, Request};

fn main() {
    afl::fuzz!(|data: &[u8]| {
        let _ = decode::<Header>(data);
        if let Ok(request) = decode::<Request>(data) {
            if let Some(embeddings) = &request.embeddings {
                if let Ok((rows, dim)) = embeddings.shape_checked() {
                    // The fuzzer's inputs are small, so the values are too.
                    assert_eq!(embeddings.to_f64().unwrap().len(), rows * dim);
                }
                if let Ok(shape) = embeddings.any_shape_checked() {
                    let values: usize = shape.iter().product();
                    assert_eq!(embeddings.to_f64().unwrap().len(), values);
                }
            }
            for flags in [&request.observed, &request.episode_ends].into_iter().flatten() {
                if let Ok(read) = flags.to_flags("observed") {
                    assert_eq!(read.values.len(), flags.data.len());
                }
            }
            if let Some(config) = &request.config {
                let _ = config.to_config().map(|c| c.validate());
            }
        }
    });
}
