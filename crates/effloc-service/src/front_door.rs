//! The one way a frame comes in, whatever its protocol: admitted to its scene's queue
//! first (an unknown, loading or full scene refuses the upload unread), then its image
//! read within the byte budget (the protocol's part, an [`Arrival`]), then the
//! pipeline, then the [`Answer`]. HTTP, gRPC and `effloc predict` all call
//! [`Relocalizer::serve`], so a new stage is added once.

use std::future::Future;

use crate::refinement::RefineRequest;
use crate::{Answer, Refusal, Relocalizer, ServiceError, Upload};
use effloc_core::memory::ByteBudget;
use effloc_core::metrics::Protocol;

/// How a protocol reads a request's image once the request is admitted.
pub trait Arrival: Send {
    /// The image, with the budget's bytes held for it from before its first byte was
    /// buffered (`budget` is the service's); or why it did not arrive.
    fn arrive(self, budget: &ByteBudget) -> impl Future<Output = Result<Upload, ServiceError>> + Send;
}

/// An image already whole in memory and outside any budget (`effloc predict`'s files).
impl Arrival for Upload {
    async fn arrive(self, _: &ByteBudget) -> Result<Upload, ServiceError> {
        Ok(self)
    }
}

/// What a front end asks of one frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameRequest<'a> {
    /// The front end (the in-flight gauge's label).
    pub protocol: Protocol,
    /// The scene it names; `None`: the default scene.
    pub scene: Option<&'a str>,
    /// Its refinement choice and camera, already checked.
    pub refine: RefineRequest,
}

/// What the front door did with a frame.
#[derive(Debug)]
pub struct Served {
    /// The scene it was for, when that is a known one (the request metrics' label).
    pub scene: Option<String>,
    /// Whether its image was read: a refusal before that leaves the client's bytes
    /// unread on the connection (HTTP then closes it).
    pub image_read: bool,
    /// The answer, or why there is none.
    pub result: Result<Answer, ServiceError>,
}

impl Relocalizer {
    /// One frame from any front end: admission, its image's arrival, the pipeline.
    pub async fn serve(&self, request: FrameRequest<'_>, image: impl Arrival) -> Served {
        let admission = match self.admit(request.protocol, request.scene).await {
            Ok(admission) => admission,
            Err(Refusal { scene, error }) => return Served { scene, image_read: false, result: Err(error) },
        };
        let scene = Some(admission.scene().to_string());
        let upload = match image.arrive(self.budget()).await {
            Ok(upload) => upload,
            Err(error) => return Served { scene, image_read: false, result: Err(error) },
        };
        let answered = self.relocalize_admitted(admission, upload, request.refine).await;
        Served { scene, image_read: true, result: answered.map(|r| Answer::from(&r)) }
    }
}
